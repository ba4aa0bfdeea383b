"""Replay buffer: every sample checked against an independent ground truth.

Each observation carries a unique id (state[0]), its episode (state[1]) and step (state[2]), and its depth is filled
with ``id % 251``, so a sample can be traced back to exactly what was pushed. The ground truth knows nothing about
slots: per stream it keeps the ids of the last L observations written (the ring's contents) and the transitions
recorded; a transition is sampleable iff its observation and its next observation are both among them.
"""

from __future__ import annotations

import numpy as np
import pytest

from dprl_flight.learn.buffer import ReplayBuffer

FIELDS = {"depth": ((1, 4, 5), np.uint8), "state": ((3,), np.float32)}
A = 4


def make_obs(ids, episodes, steps) -> dict:
    ids = np.asarray(ids)
    state = np.stack([ids, episodes, steps], axis=1).astype(np.float32)
    depth = np.broadcast_to((ids % 251).astype(np.uint8)[:, None, None, None], (len(ids), 1, 4, 5)).copy()
    return {"depth": depth, "state": state}


class Driver:
    """Pushes episodes of random lengths into a buffer and mirrors them in a slot-free ground truth."""

    def __init__(self, buf: ReplayBuffer, seed: int = 0, p_end: float = 0.25):
        self.buf, self.rng, self.p_end = buf, np.random.default_rng(seed), p_end
        self.ring = buf.capacity // buf.num_streams
        self.written = [[] for _ in range(buf.num_streams)]    # per stream: ids in write order
        self.trans = {}                                          # obs id -> (stream, next id, action, reward, term)
        self.state = [None] * buf.num_streams                    # per stream: (current id, episode, step) or None
        self.next_id, self.next_ep = 0, 0

    def _new(self, k):
        ids = np.arange(self.next_id, self.next_id + k)
        self.next_id += k
        return ids

    def begin(self, streams):
        ids = self._new(len(streams))
        eps = np.arange(self.next_ep, self.next_ep + len(streams))
        self.next_ep += len(streams)
        self.buf.begin(np.array(streams), make_obs(ids, eps, np.zeros(len(streams))))
        for s, i, e in zip(streams, ids, eps):
            self.written[s].append(int(i))
            self.state[s] = (int(i), int(e), 0)

    def step(self, streams):
        """One append for `streams` (beginning first those that need it)."""
        need = [s for s in streams if self.state[s] is None]
        if need:
            self.begin(need)
        k = len(streams)
        ids = self._new(k)
        action = self.rng.normal(size=(k, A)).astype(np.float32)
        reward = self.rng.normal(size=k).astype(np.float32)
        end = self.rng.random(k) < self.p_end
        term = end & (self.rng.random(k) < 0.5)
        trunc = end & ~term
        eps = np.array([self.state[s][1] for s in streams])
        steps = np.array([self.state[s][2] + 1 for s in streams])
        self.buf.append(np.array(streams), action, reward, term, trunc, make_obs(ids, eps, steps))
        for j, s in enumerate(streams):
            cur = self.state[s][0]
            self.trans[cur] = (s, int(ids[j]), action[j], reward[j], bool(term[j]))
            self.written[s].append(int(ids[j]))
            self.state[s] = None if end[j] else (int(ids[j]), int(eps[j]), int(steps[j]))

    def random_step(self):
        n = self.buf.num_streams
        streams = sorted(self.rng.choice(n, size=self.rng.integers(1, n + 1), replace=False).tolist())
        self.step(streams)

    def sampleable(self) -> dict:
        stored = [set(w[-self.ring:]) for w in self.written]
        return {i: t for i, t in self.trans.items() if i in stored[t[0]] and t[1] in stored[t[0]]}

    def check(self, n_samples: int = 0) -> None:
        truth = self.sampleable()
        assert len(self.buf) == len(truth)
        if not n_samples or not truth:
            return
        b = self.buf.sample(n_samples)
        ids = b.obs["state"][:, 0].astype(int)
        nids = b.next_obs["state"][:, 0].astype(int)
        for j, (i, ni) in enumerate(zip(ids, nids)):
            assert i in truth, f"sampled obs {i} is not a stored transition"
            s, want_next, action, reward, term = truth[i]
            assert ni == want_next
            assert b.index[j] // self.ring == s
            np.testing.assert_array_equal(b.action[j], action)
            assert b.reward[j] == reward
            assert b.terminated[j] == float(term)
        # depth was stored once per observation and travels with it
        np.testing.assert_array_equal(b.obs["depth"][:, 0, 0, 0], ids % 251)
        np.testing.assert_array_equal(b.next_obs["depth"][:, 0, 0, 0], nids % 251)
        if n_samples >= 50 * len(truth):
            assert set(ids) == set(truth), "some sampleable transitions were never drawn"


# ------------------------------------------------------------------------------------------------ basics


def test_single_stream_three_episodes():
    buf = ReplayBuffer(100, 1, FIELDS, action_dim=A, seed=1)
    # (length, how it ends): the final observation gets a marker step 1000 + episode.
    episodes = [(5, "terminated"), (3, "truncated"), (4, "terminated")]
    oid = 0
    for ep, (n, how) in enumerate(episodes):
        buf.begin([0], make_obs([oid], [ep], [0]))
        oid += 1
        for t in range(1, n + 1):
            last = t == n
            step = 1000 + ep if last else t
            buf.append([0], np.full((1, A), ep * 10 + t, np.float32), [t / 10], [last and how == "terminated"],
                       [last and how == "truncated"], make_obs([oid], [ep], [step]))
            oid += 1
    assert len(buf) == 12
    b = buf.sample(2000)
    o, no = b.obs["state"], b.next_obs["state"]
    ep, t = o[:, 1].astype(int), o[:, 2].astype(int)
    lengths = np.array([n for n, _ in episodes])[ep]
    assert (no[:, 1] == ep).all(), "next observation from another episode"
    last = t == lengths - 1
    assert (no[~last, 2] == t[~last] + 1).all()
    assert (no[last, 2] == 1000 + ep[last]).all(), "last transition must lead to the recorded final observation"
    assert (no[:, 0] == o[:, 0] + 1).all()
    assert (t < lengths).all(), "a final observation was sampled as a transition"
    np.testing.assert_array_equal(b.action[:, 0], ep * 10 + t + 1)
    np.testing.assert_allclose(b.reward, (t + 1) / 10, rtol=1e-6)
    # terminated only on the last step of episodes 0 and 2; truncation (episode 1) bootstraps: 0.0
    want_term = last & (ep != 1)
    np.testing.assert_array_equal(b.terminated, want_term.astype(np.float32))
    assert len({(a, b_) for a, b_ in zip(ep, t)}) == 12, "all 12 transitions should be drawn"


def test_sample_shapes_and_dtypes():
    buf = ReplayBuffer(20, 2, FIELDS, action_dim=A)
    d = Driver(buf)
    for _ in range(5):
        d.step([0, 1])
    b = buf.sample(7)
    assert b.obs["depth"].shape == b.next_obs["depth"].shape == (7, 1, 4, 5)
    assert b.obs["depth"].dtype == np.uint8 and b.obs["state"].dtype == np.float32
    assert b.action.shape == (7, A) and b.action.dtype == np.float32
    for k in ("reward", "terminated"):
        assert getattr(b, k).shape == (7,) and getattr(b, k).dtype == np.float32
    assert b.index.shape == (7,) and b.index.dtype == np.int64


def test_interleaved_streams_no_wrap():
    buf = ReplayBuffer(3 * 400, 3, FIELDS, action_dim=A, seed=2)
    d = Driver(buf, seed=2, p_end=0.1)
    for i in range(200):
        d.random_step()
        d.check(n_samples=64 if i % 20 == 0 else 0)
    d.check(n_samples=20000)


# ------------------------------------------------------------------------------------------------ wrap-around


@pytest.mark.parametrize("capacity,streams,p_end", [(12, 2, 0.25), (12, 2, 0.6), (4, 2, 0.3), (5, 2, 0.3),
                                                    (7, 3, 0.2), (2, 1, 0.3), (9, 1, 0.15)])
def test_wraparound_matches_ground_truth(capacity, streams, p_end):
    buf = ReplayBuffer(capacity, streams, FIELDS, action_dim=A, seed=3)
    d = Driver(buf, seed=capacity * 10 + streams, p_end=p_end)
    for i in range(600):
        d.random_step()
        d.check(n_samples=32 if i % 3 == 0 else 0)
        if i % 100 == 99:
            d.check(n_samples=3000)                              # coverage: every sampleable one gets drawn
    assert d.next_ep > 50, "the test should run through many episodes"


def _n_step_truth(truth: dict, i: int, n: int, gamma: float):
    """(return, terminated, steps, bootstrap obs id) of up to n steps from obs id i, from the slot-free truth: the
    walk continues while the episode has not terminated and the next observation's own transition is stored."""
    s, nxt, _, r, term = truth[i]
    ret, steps = float(r), 1
    while steps < n and not term and nxt in truth:
        _, nn, _, r, term = truth[nxt]
        ret += gamma ** steps * float(r)
        steps, nxt = steps + 1, nn
    return ret, term, steps, nxt


@pytest.mark.parametrize("capacity,streams,p_end,n", [(400, 2, 0.1, 3), (12, 2, 0.3, 3), (9, 1, 0.15, 5),
                                                      (2, 1, 0.3, 3)])
def test_n_step_returns_match_ground_truth(capacity, streams, p_end, n):
    gamma = 0.9
    buf = ReplayBuffer(capacity, streams, FIELDS, action_dim=A, seed=4)
    d = Driver(buf, seed=capacity + n, p_end=p_end)
    for i in range(300):
        d.random_step()
        if i % 10 != 9:
            continue
        truth = d.sampleable()
        b = buf.sample(64, n_step=n, gamma=gamma)
        ids = b.obs["state"][:, 0].astype(int)
        for j, i0 in enumerate(ids):
            ret, term, steps, boot = _n_step_truth(truth, int(i0), n, gamma)
            assert b.reward[j] == pytest.approx(ret, rel=1e-5, abs=1e-6)
            assert b.terminated[j] == float(term)
            assert b.discount[j] == pytest.approx(gamma ** steps)
            assert int(b.next_obs["state"][j, 0]) == boot
            np.testing.assert_array_equal(b.action[j], truth[int(i0)][2])  # the first step's action
    one = buf.sample(32)  # n_step=1: the plain transition, discount gamma
    assert np.allclose(one.discount, 0.99)


def test_n_step_stops_at_termination_and_bootstraps_at_truncation_by_hand():
    buf = ReplayBuffer(100, 1, FIELDS, action_dim=A, seed=1)
    # episode 0: rewards 1, 2, 4 then terminated; episode 1: rewards 1, 1 then truncated (final obs id 6)
    oid = 0
    for ep, (rewards, how) in enumerate([([1, 2, 4], "term"), ([1, 1], "trunc")]):
        buf.begin([0], make_obs([oid], [ep], [0]))
        oid += 1
        for t, r in enumerate(rewards, start=1):
            last = t == len(rewards)
            buf.append([0], np.zeros((1, A), np.float32), [r], [last and how == "term"], [last and how == "trunc"],
                       make_obs([oid], [ep], [t]))
            oid += 1
    b = buf.sample(500, n_step=3, gamma=0.5)
    got = {int(i): (float(r), float(tm), float(dc), int(nx)) for i, r, tm, dc, nx in
           zip(b.obs["state"][:, 0], b.reward, b.terminated, b.discount, b.next_obs["state"][:, 0])}
    assert got == {0: (1 + 1 + 1, 1.0, 0.125, 3), 1: (2 + 2, 1.0, 0.25, 3), 2: (4, 1.0, 0.5, 3),
                   4: (1 + 0.5, 0.0, 0.25, 6), 5: (1, 0.0, 0.5, 6)}
    with pytest.raises(ValueError, match="n_step"):
        buf.sample(4, n_step=0)


def test_ring_of_two_pending_obs_is_next_of_oldest():
    """L = 2: the pending observation's successor slot is the oldest slot."""
    buf = ReplayBuffer(2, 1, FIELDS, action_dim=A)
    act = np.zeros((1, A), np.float32)
    buf.begin([0], make_obs([0], [0], [0]))                     # slot 0: o0 (pending)
    assert len(buf) == 0
    buf.append([0], act, [0], [False], [False], make_obs([1], [0], [1]))   # slot 1: o1; 0 -> 1
    assert len(buf) == 1
    buf.append([0], act, [0], [False], [False], make_obs([2], [0], [2]))   # slot 0: o2 overwrites o0; 1 -> 0
    assert len(buf) == 1
    b = buf.sample(50)
    assert (b.obs["state"][:, 0] == 1).all() and (b.next_obs["state"][:, 0] == 2).all()
    buf.append([0], act, [0], [True], [False], make_obs([3], [0], [3]))    # slot 1: final o3; o2 -> o3
    b = buf.sample(50)
    assert len(buf) == 1 and (b.obs["state"][:, 0] == 2).all() and (b.next_obs["state"][:, 0] == 3).all()
    assert (b.terminated == 1.0).all()
    buf.begin([0], make_obs([4], [1], [0]))                     # slot 0: o4 overwrites o2: o2 -> o3 is gone
    assert len(buf) == 0
    with pytest.raises(RuntimeError):
        buf.sample(1)


def test_overwrite_invalidates_predecessor_by_hand():
    """L = 3, one long episode: after each wrap exactly the two newest transitions remain."""
    buf = ReplayBuffer(3, 1, FIELDS, action_dim=A)
    buf.begin([0], make_obs([0], [0], [0]))
    for t in range(1, 10):
        buf.append([0], np.zeros((1, A), np.float32), [0], [False], [False], make_obs([t], [0], [t]))
        b = buf.sample(200)
        assert len(buf) == min(t, 2)
        assert set(b.obs["state"][:, 0].astype(int)) == set(range(max(0, t - 2), t))
        assert (b.next_obs["state"][:, 0] == b.obs["state"][:, 0] + 1).all()


# ------------------------------------------------------------------------------------------------ sampling


def ten_transitions(capacity=40) -> ReplayBuffer:
    """One stream, one episode of 10 transitions (observation ids 0-10), nothing ended."""
    buf = ReplayBuffer(capacity, 1, FIELDS, action_dim=A, seed=5)
    buf.begin([0], make_obs([0], [0], [0]))
    for t in range(1, 11):
        buf.append([0], np.zeros((1, A), np.float32), [0], [False], [False], make_obs([t], [0], [t]))
    return buf


@pytest.mark.parametrize("capacity", [12, 2000])   # dense: rejection sampling; sparse: direct draw among valid
def test_sampling_is_uniform(capacity):
    buf = ten_transitions(capacity)
    counts = np.bincount(buf.sample(20000).obs["state"][:, 0].astype(int), minlength=10)
    assert len(buf) == 10 and counts.size == 10
    assert np.all(np.abs(counts - 2000) < 300), counts


def test_prioritised_sampling_draws_in_proportion_and_its_weights_undo_it():
    """Transition i (observation id i) gets priority i + 1: drawn with probability (i + 1) / 55, and with beta = 1
    its weight (N P(i))^-1 over the batch's largest is 1 / (i + 1) (the batch holds transition 0, the least likely)."""
    buf = ten_transitions()
    buf.update_priorities(np.flatnonzero(buf.valid), np.arange(10.0) + 1, alpha=1.0, eps=0.0)
    b = buf.sample(55_000, priority_beta=1.0)
    ids = b.obs["state"][:, 0].astype(int)
    counts = np.bincount(ids, minlength=10)
    assert counts.size == 10
    np.testing.assert_allclose(counts / 1000, np.arange(1, 11), atol=0.35)   # ~4.5 sigma at the largest count
    np.testing.assert_allclose(b.weight, 1.0 / (ids + 1), rtol=1e-6)
    np.testing.assert_array_equal(b.next_obs["state"][:, 0], ids + 1)        # still the right transitions
    flat = buf.sample(100, priority_beta=0.0)
    np.testing.assert_array_equal(flat.weight, np.ones(100, np.float32))
    assert buf.sample(100).weight is None                                    # no beta: uniform, unweighted
    # alpha flattens: 0 makes every priority (|td| + eps)^0 = 1, i.e. uniform again
    buf.update_priorities(np.flatnonzero(buf.valid), np.arange(10.0) * 100, alpha=0.0)
    counts = np.bincount(buf.sample(20_000, priority_beta=0.5).obs["state"][:, 0].astype(int), minlength=10)
    assert np.all(np.abs(counts - 2000) < 300), counts


def test_priorities_follow_validity_through_wraparound_and_new_transitions_get_the_largest():
    buf = ReplayBuffer(30, 3, FIELDS, action_dim=A, seed=8)
    drv = Driver(buf, seed=8, p_end=0.2)
    rng = np.random.default_rng(8)
    for _ in range(60):                                                      # several wraps of each 10-slot ring
        drv.random_step()
        if len(buf):
            b = buf.sample(8, priority_beta=0.4)
            assert buf.valid[b.index].all(), "a slot without a transition was drawn"
            assert set(b.obs["state"][:, 0].astype(int)) <= set(drv.sampleable())
            buf.update_priorities(b.index, rng.exponential(size=8), alpha=0.6)
        np.testing.assert_array_equal(buf.priority > 0, buf.valid)
    before = buf.valid.copy()
    drv.step([0, 1, 2])
    new = buf.valid & ~before
    assert new.any() and np.all(buf.priority[new] == buf.max_priority)
    assert buf.max_priority == pytest.approx(max(1.0, buf.priority.max()))


def test_priority_errors_name_the_problem():
    buf = ten_transitions()
    with pytest.raises(ValueError, match="td_error"):
        buf.update_priorities(np.array([0, 1]), np.array([1.0, np.nan]), alpha=0.6)
    with pytest.raises(ValueError, match="td_error"):
        buf.update_priorities(np.array([0, 1]), np.array([1.0]), alpha=0.6)
    with pytest.raises(ValueError, match="priority_beta"):
        buf.sample(4, priority_beta=1.5)


def test_sample_observations_are_distinct_stored_ones_and_leave_training_sampling_alone():
    buf = ReplayBuffer(60, 3, FIELDS, action_dim=A, seed=4)
    drv = Driver(buf, seed=4)
    for _ in range(80):  # several wraps
        drv.random_step()
    stored = set(drv.sampleable())
    rng_before = buf.rng.bit_generator.state
    got = buf.sample_observations(20, np.random.default_rng(0), ("state",))
    assert set(got) == {"state"}
    ids = got["state"][:, 0].astype(int)
    assert len(ids) == 20 and len(set(ids)) == 20 and set(ids) <= stored
    everything = buf.sample_observations(10_000, np.random.default_rng(1))  # more than stored: each once
    assert sorted(everything["state"][:, 0].astype(int)) == sorted(stored)
    np.testing.assert_array_equal(everything["depth"][:, 0, 0, 0], everything["state"][:, 0].astype(int) % 251)
    assert buf.rng.bit_generator.state == rng_before


def test_sample_empty_raises():
    buf = ReplayBuffer(10, 2, FIELDS, action_dim=A)
    with pytest.raises(RuntimeError):
        buf.sample(4)
    buf.begin([0, 1], make_obs([0, 1], [0, 1], [0, 0]))
    with pytest.raises(RuntimeError):
        buf.sample(4)


# ------------------------------------------------------------------------------------------------ errors


def test_errors():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(5, 3, FIELDS)
    buf = ReplayBuffer(20, 2, FIELDS, action_dim=A)
    act, no = np.zeros((1, A), np.float32), make_obs([9], [0], [1])
    with pytest.raises(RuntimeError, match="stream 1"):
        buf.append([1], act, [0], [False], [False], no)
    buf.begin([0, 1], make_obs([0, 1], [0, 1], [0, 0]))
    buf.append([1], act, [0], [False], [True], no)               # truncated: must begin again
    with pytest.raises(RuntimeError, match="stream 1"):
        buf.append([1], act, [0], [False], [False], no)
    buf.append([0], act, [0], [True], [False], no)               # terminated: same
    with pytest.raises(RuntimeError, match="stream 0"):
        buf.append([0, 1], np.zeros((2, A), np.float32), [0, 0], [False] * 2, [False] * 2,
                   make_obs([5, 6], [0, 0], [0, 0]))
    buf.begin([0], make_obs([2], [2], [0]))
    with pytest.raises(KeyError, match="state"):
        buf.append([0], act, [0], [False], [False], {"depth": no["depth"]})
    with pytest.raises(ValueError, match="priv"):
        buf.append([0], act, [0], [False], [False], dict(no, priv=np.zeros((1, 3), np.float32)))
    with pytest.raises(KeyError, match="depth"):
        buf.begin([1], {"state": no["state"]})
    with pytest.raises(ValueError, match="depth"):
        buf.append([0], act, [0], [False], [False], dict(no, depth=np.zeros((1, 1, 5, 4), np.uint8)))
    with pytest.raises(ValueError, match="depth"):
        buf.append([0], act, [0], [False], [False], dict(no, depth=np.zeros((1, 1, 4, 5), np.float32)))
    with pytest.raises(ValueError, match="action"):
        buf.append([0], np.zeros((1, 3), np.float32), [0], [False], [False], no)
    with pytest.raises(ValueError, match="twice"):
        buf.begin([1, 1], make_obs([3, 4], [0, 0], [0, 0]))
    with pytest.raises(ValueError, match="stream 2"):
        buf.begin([2], make_obs([3], [0], [0]))
    # failed calls changed nothing: stream 0 still steps from observation 2
    n = len(buf)
    buf.append([0], act, [0], [False], [False], make_obs([7], [2], [1]))
    assert len(buf) == n + 1


# ------------------------------------------------------------------------------------------------ memory


def test_memory_clean_mode_50k():
    depth, state = ((1, 80, 100), np.uint8), ((8,), np.float32)
    fields = {"depth": depth, "clean_depth": depth, "state": state, "clean_state": state}
    buf = ReplayBuffer(50_000, 3, fields)                       # np.zeros: pages are mapped lazily, nothing touched
    per_slot = 2 * 8000 + 2 * 32 + 4 * 4 + 4 + 1 + 1
    assert buf.nbytes == (50_000 // 3) * 3 * per_slot + 3 * (8 + 8 + 1)
    assert buf.nbytes < 2e9
    line = buf.describe()
    assert "\n" not in line and "capacity 50000 (3 streams x 16666 slots)" in line
    assert "clean_depth uint8" in line and "MB" in line
    print(line)


# ------------------------------------------------------------------------------------------------ save / load


def test_save_load_round_trip(tmp_path):
    buf = ReplayBuffer(12, 2, FIELDS, action_dim=A, seed=7)
    d = Driver(buf, seed=7)
    for _ in range(40):
        d.random_step()
    buf.sample(5)                                                # advance the rng: its state must be saved
    path = tmp_path / "replay"                                   # no suffix: saved exactly there
    buf.save(path)
    assert path.exists() and not (tmp_path / "replay.tmp").exists()
    other = ReplayBuffer.load(path)
    assert len(other) == len(buf) and other.nbytes == buf.nbytes
    for x, y in ((buf.sample(64), other.sample(64)), (buf.sample(3), other.sample(3))):
        np.testing.assert_array_equal(x.index, y.index)
        for k in ("obs", "next_obs"):
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(x, k)[f], getattr(y, k)[f])
        for k in ("action", "reward", "terminated"):
            np.testing.assert_array_equal(getattr(x, k), getattr(y, k))
    # the stream counters came back too: both continue identically
    for dd in (Driver(buf, seed=99), Driver(other, seed=99)):
        dd.begin([0, 1])                                         # begin mid-episode: the pending obs is dropped
        for _ in range(10):
            dd.step([0, 1])
    np.testing.assert_array_equal(buf.sample(32).index, other.sample(32).index)
    # priorities are not saved: every loaded transition starts at 1
    loaded = ReplayBuffer.load(path)
    np.testing.assert_array_equal(loaded.priority, loaded.valid.astype(float))


def test_load_corrupt_or_mismatched(tmp_path):
    bad = tmp_path / "garbage.npz"
    bad.write_bytes(b"not a buffer at all")
    with pytest.raises(ValueError, match="garbage.npz"):
        ReplayBuffer.load(bad)
    buf = ReplayBuffer(12, 2, FIELDS, action_dim=A)
    Driver(buf).step([0, 1])
    good = tmp_path / "good.npz"
    buf.save(good)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.npz"):
        ReplayBuffer.load(cut)
    # a well-formed npz whose arrays do not fit its metadata
    with np.load(good) as z:
        arrays = dict(z)
    arrays["obs.depth"] = arrays["obs.depth"][:, :, :2]
    odd = tmp_path / "odd.npz"
    np.savez(odd, **arrays)
    with pytest.raises(ValueError, match="odd.npz"):
        ReplayBuffer.load(odd)
    with pytest.raises(ValueError, match="missing.npz"):
        ReplayBuffer.load(tmp_path / "missing.npz")


def test_noisy_profile_is_the_nearest_range_per_column_in_the_upper_half():
    from dprl_flight.learn.features import noisy_profile

    depth = np.zeros((2, 1, 8, 5), np.uint8)
    depth[0, 0, 1, 2] = 255  # 0 m in column 2, upper half
    depth[0, 0, 3, 2] = 51   # farther in the same column: the nearest wins
    depth[0, 0, 6, 4] = 255  # lower half (ground): ignored
    depth[1, 0, 0, :] = 102
    got = noisy_profile(depth)
    np.testing.assert_allclose(got, [[1, 1, 0, 1, 1], [0.6] * 5], atol=1e-7)
