"""SequenceReplay: ring semantics, vectorised sampling, reproducibility and chunked persistence."""

import json
import os
import pickle

import numpy as np
import pytest
import torch

import dreamer_sac.replay.persistence as replay_mod
from dreamer_sac.data import FIELDS
from dreamer_sac.replay import REWARD_COLUMNS, ReplayRow, SequenceReplay

IMG = (3, 4, 4)
V, A = 3, 2


def episode_rows(start_id: int, length: int, terminated: bool = True):
    """Columns of one episode with `length` actions (length + 1 rows); vector[:, 0] is a global row id."""
    n = length + 1
    ids = np.arange(start_id, start_id + n, dtype=np.float32)
    cols = dict(
        image=(np.arange(start_id, start_id + n)[:, None, None, None] % 251 * np.ones((1,) + IMG)).astype(np.uint8),
        vector=np.stack([ids, np.zeros(n), np.ones(n)], 1).astype(np.float32),
        action=np.stack([ids, -ids], 1).astype(np.float32),
        r_eff=np.r_[np.full(length, 0.5), 0.0],
        r_lane=np.zeros(n),
        r_term=np.zeros(n),
        terminated=np.zeros(n),
        truncated=np.zeros(n),
        is_first=np.r_[1.0, np.zeros(length)],
        is_last=np.r_[np.zeros(length), 1.0],
    )
    cols["action"][-1] = 0
    if terminated:
        cols["terminated"][length - 1] = 1.0
    else:
        cols["truncated"][length - 1] = 1.0
    return cols


def _row(cols) -> ReplayRow:
    """One row's columns (as episode_rows gives them) as a ReplayRow."""
    return ReplayRow(cols["image"], cols["vector"], cols["action"], {k: cols[k] for k in REWARD_COLUMNS},
                     terminated=bool(cols["terminated"]), truncated=bool(cols["truncated"]),
                     is_first=bool(cols["is_first"]), is_last=bool(cols["is_last"]))


def fill(buf, n_episodes, length=6, start_id=0):
    sid = start_id
    for e in range(n_episodes):
        buf.add_batch(**episode_rows(sid, length, terminated=e % 2 == 0))
        sid += length + 1
    return sid


def make(capacity=50, seed=0, chunk_rows=8):
    return SequenceReplay(capacity, IMG, V, A, seed=seed, chunk_rows=chunk_rows)


def row_ids(batch):
    return batch.vector[..., 0].numpy().astype(np.int64)


def test_add_and_add_batch_agree_and_ring_overwrites_oldest():
    a, b = make(capacity=20), make(capacity=20)
    cols = {k: np.asarray(v) for k, v in episode_rows(0, 29).items()}  # 30 rows > capacity
    for i in range(30):
        a.add(_row({k: v[i] for k, v in cols.items()}))
    b.add_batch(**{k: v[:7] for k, v in cols.items()})
    b.add_batch(**{k: v[7:] for k, v in cols.items()})
    c = make(capacity=20)
    c.add_batch(**cols)  # one batch larger than the capacity
    for buf in (a, b, c):
        assert len(buf) == 20 and buf.total_added == 30 and buf.oldest == 10
        held = sorted(buf._data["vector"][:, 0].astype(int))
        assert held == list(range(10, 30))
    for k in FIELDS:
        np.testing.assert_array_equal(a._data[k], b._data[k])
        np.testing.assert_array_equal(a._data[k], c._data[k])


def test_add_validates_shapes_and_dtype():
    buf = make()
    cols = {k: np.asarray(v)[0] for k, v in episode_rows(0, 3).items()}
    with pytest.raises(TypeError, match="uint8"):
        buf.add(_row({**cols, "image": cols["image"].astype(np.float32)}))
    with pytest.raises(ValueError, match="vector"):
        buf.add(_row({**cols, "vector": np.zeros(V + 1)}))
    with pytest.raises(KeyError, match=r"missing \['r_term'\]"):
        buf.add(ReplayRow(cols["image"], cols["vector"], cols["action"], {"r_eff": 1.0, "r_lane": 0.0}))
    with pytest.raises(KeyError, match=r"unknown \['r_speed'\]"):
        buf.add(ReplayRow(cols["image"], cols["vector"], cols["action"], {"r_eff": 1.0, "r_lane": 0.0, "r_term": 0.0,
                                                                          "r_speed": 1.0}))
    with pytest.raises(KeyError, match="missing"):
        buf.add_batch(image=np.zeros((1,) + IMG, np.uint8))


def test_sample_shapes_and_consecutive_rows_never_cross_write_pointer():
    buf = make(capacity=37)
    fill(buf, 12, length=6)  # 84 rows through a 37-row ring: wrapped twice
    b = buf.sample(64, 9)
    b.validate()
    assert b.shape == (64, 9) and b.image.shape == (64, 9) + IMG and b.image.dtype == torch.uint8
    assert b.vector.dtype == torch.float32 and b.is_first.shape == (64, 9)
    ids = row_ids(b)
    assert (np.diff(ids, axis=1) == 1).all(), "segments must be consecutive in insertion order"
    assert ids.min() >= buf.oldest and ids.max() < buf.total_added
    # images travel with their rows
    assert (b.image[:, :, 0, 0, 0].numpy() == ids % 251).all()


def test_sample_is_uniform_over_all_valid_starts():
    buf = make(capacity=30)
    fill(buf, 6, length=6)  # 42 rows, held: absolute 12..41
    seq = 5
    starts = buf.sample_starts(20000, seq)
    valid = np.arange(buf.oldest, buf.total_added - seq + 1)
    counts = np.array([(starts == s).sum() for s in valid])
    assert set(np.unique(starts)) == set(valid)
    expected = 20000 / len(valid)
    assert counts.min() > 0.75 * expected and counts.max() < 1.25 * expected


def test_terminal_rows_are_the_held_terminated_rows():
    buf = make(capacity=30)
    assert len(buf.terminal_rows()) == 0
    fill(buf, 6, length=6)  # 42 rows, held 12..41; episodes 0, 2, 4 terminated at their row 5
    # episode e starts at absolute 7e; terminated row 7e + 5 for e = 0, 2, 4 -> 5, 19, 33 (5 is evicted)
    assert buf.terminal_rows().tolist() == [19, 33]
    buf.add_batch(**episode_rows(42, 6, terminated=True))  # held 19..48: adds 47
    assert buf.terminal_rows().tolist() == [19, 33, 47]


def test_terminal_starts_hold_the_terminal_row_and_its_final_row_at_uniform_positions():
    buf = make(capacity=30)
    fill(buf, 6, length=6)  # terminal rows 19 and 33; held 12..41
    seq = 5
    starts = buf.sample_terminal_starts(40000, seq)
    assert starts.min() >= buf.oldest and (starts + seq).max() <= buf.total_added
    for e in (19, 33):  # each segment holds e and e + 1; e takes positions 0..T-2 equally often
        mine = starts[(starts <= e) & (starts + seq >= e + 2)]
        pos = e - mine
        counts = np.bincount(pos, minlength=seq - 1)
        assert counts.size == seq - 1  # never at the last position (its final row would be cut)
        assert counts.min() > 0.85 * counts.mean() and counts.max() < 1.15 * counts.mean()
    # every start serves one of the two (20000 each, within sampling noise)
    near = ((starts <= 19) & (starts + seq >= 21)) | ((starts <= 33) & (starts + seq >= 35))
    assert near.all()
    assert abs(((starts <= 19) & (starts + seq >= 21)).sum() - 20000) < 600


def test_terminal_start_near_the_newest_row_is_moved_inside_and_keeps_both_rows():
    buf = make(capacity=30)
    fill(buf, 5, length=6)  # 35 rows; terminal rows 5, 19, 33; row 34 is the newest
    seq = 8
    starts = buf.sample_terminal_starts(5000, seq)
    assert starts.max() == buf.total_added - seq == 27  # 33 at position 6 would start at 27: fine; clipped there
    assert ((starts <= 33) & (starts + seq >= 35)).sum() + ((starts <= 19) & (starts + seq >= 21)).sum() \
        + ((starts <= 5) & (starts + seq >= 7)).sum() == 5000


def test_terminal_starts_with_burn_in_place_the_terminal_row_after_it():
    """train.burn_in = K: the terminal row takes the positions K .. T - 2 of the K + T rows equally
    often (never a burn-in row, so it is trained), and burn_in 0 draws exactly as before."""
    buf = make(capacity=30)
    fill(buf, 6, length=6)  # terminal rows 19 and 33; held 12..41
    K, seq = 3, 8
    starts = buf.sample_terminal_starts(20000, seq, burn_in=K)
    assert starts.min() >= buf.oldest and (starts + seq).max() <= buf.total_added
    pos = np.concatenate([e - starts[(starts <= e) & (starts + seq >= e + 2)] for e in (19, 33)])
    assert pos.size == 20000  # one terminal row in every segment
    counts = np.bincount(pos, minlength=seq - 1)
    assert counts[:K].sum() == 0 and (counts[K:] > 0.85 * 20000 / (seq - 1 - K)).all()
    a, c = make(capacity=30, seed=5), make(capacity=30, seed=5)
    fill(a, 6), fill(c, 6)
    assert (a.sample_terminal_starts(50, seq) == c.sample_terminal_starts(50, seq, burn_in=0)).all()
    assert buf.sample(4, seq, terminal_fraction=1.0, burn_in=K).terminated[:, K:].sum(1).tolist() == [1, 1, 1, 1]
    with pytest.raises(ValueError, match="burn_in=7"):
        buf.sample_terminal_starts(4, seq, burn_in=7)


def test_sample_with_terminal_fraction_mixes_uniform_and_terminal_segments():
    buf = make(capacity=200)
    fill(buf, 20, length=6)  # 140 rows; 10 terminated episodes
    b = buf.sample(16, 4, terminal_fraction=0.25)
    term = b.terminated.numpy()
    assert b.shape == (16, 4) and term[12:].sum(1).tolist() == [1, 1, 1, 1]  # the last round(16 * 0.25) = 4
    ids = row_ids(b)
    assert (np.diff(ids, axis=1) == 1).all()
    # fraction 0 draws exactly as before (same rng stream as sample_starts)
    a, c = make(capacity=200, seed=3), make(capacity=200, seed=3)
    fill(a, 20), fill(c, 20)
    assert (row_ids(a.sample(16, 4, terminal_fraction=0.0)) == a.gather(c.sample_starts(16, 4), 4).vector[..., 0]
            .numpy().astype(np.int64)).all()
    # no terminal row held yet: uniform
    d = make(capacity=200)
    d.add_batch(**episode_rows(0, 12, terminated=False))
    assert d.sample(8, 4, terminal_fraction=1.0).shape == (8, 4)
    with pytest.raises(ValueError, match="terminal_fraction"):
        buf.sample(4, 4, terminal_fraction=1.5)


def test_sampling_is_reproducible_and_rng_state_round_trips():
    a, b = make(seed=3), make(seed=3)
    fill(a, 5)
    fill(b, 5)
    np.testing.assert_array_equal(row_ids(a.sample(8, 4)), row_ids(b.sample(8, 4)))
    state = json.loads(json.dumps(a.rng_state()))  # JSON-able
    x = row_ids(a.sample(8, 4))
    a.set_rng_state(state)
    np.testing.assert_array_equal(x, row_ids(a.sample(8, 4)))
    c = make(seed=4)
    fill(c, 5)
    assert not np.array_equal(row_ids(a.sample(16, 4)), row_ids(c.sample(16, 4)))


def test_sample_transitions_pairs_obs_with_next_obs_of_same_episode():
    buf = make(capacity=40)
    fill(buf, 9, length=5)
    t = buf.sample_transitions(500)
    assert t.shape == (500, 2)
    assert (t.is_last[:, 0] == 0).all() and (t.is_first[:, 1] == 0).all()
    ids = row_ids(t)
    assert (ids[:, 1] == ids[:, 0] + 1).all()
    # the final-observation rows (is_last) are never a transition start
    starts = buf._transition_starts()
    phys = starts % buf.capacity
    assert (buf._data["is_last"][phys] == 0).all()


def test_too_few_rows_raises():
    buf = make()
    with pytest.raises(ValueError):
        buf.sample(2, 3)
    with pytest.raises(ValueError):
        buf.sample_transitions(2)


def test_nbytes_matches_estimate():
    buf = make(capacity=123)
    assert buf.nbytes == SequenceReplay.estimate_bytes(123, IMG, V, A)
    assert SequenceReplay.estimate_bytes(1, (5, 84, 84), 0, 0) == 5 * 84 * 84 + 4 * 7


def assert_same_content(a, b):
    assert (len(a), a.total_added) == (len(b), b.total_added)
    ra = a._read_abs(a.oldest, a.total_added)
    rb = b._read_abs(b.oldest, b.total_added)
    for k in FIELDS:
        np.testing.assert_array_equal(ra[k], rb[k])


def test_save_load_round_trip_after_wrap(tmp_path):
    buf = make(capacity=30, chunk_rows=8)
    fill(buf, 7, length=6)  # 49 rows, wrapped
    buf.sample(4, 3)  # advance rng
    buf.save(tmp_path / "replay")
    other = make(capacity=30, chunk_rows=8, seed=99)
    other.load(tmp_path / "replay")
    assert_same_content(buf, other)
    np.testing.assert_array_equal(row_ids(buf.sample(8, 5)), row_ids(other.sample(8, 5)))
    # a smaller buffer keeps the newest rows
    small = SequenceReplay.from_dir(tmp_path / "replay", capacity=10)
    assert len(small) == 10 and small.oldest == buf.total_added - 10
    # `upto` drops rows newer than a checkpoint
    cut = make(capacity=30, chunk_rows=8)
    cut.load(tmp_path / "replay", upto=40)
    assert cut.total_added == 40 and row_ids(cut.gather(np.array([39]), 1))[0, 0] == 39


def test_incremental_save_never_rewrites_full_chunks(tmp_path, monkeypatch):
    d = tmp_path / "replay"
    buf = make(capacity=1000, chunk_rows=8)
    fill(buf, 3, length=6)  # 21 rows: 2 full chunks + partial
    m1 = buf.save(d)
    assert m1["chunks_written"] == 3
    full = [c["file"] for c in m1["chunks"] if c["stop"] - c["start"] == 8]
    mtimes = {f: os.stat(d / f).st_mtime_ns for f in full}
    fill(buf, 2, length=6, start_id=21)  # 35 rows: chunks 0..3 full + partial chunk 4
    m2 = buf.save(d)
    assert m2["chunks_written"] == 3  # chunk 2 (was partial) + chunk 3 + partial 4
    for f in full:
        assert os.stat(d / f).st_mtime_ns == mtimes[f]
    on_disk = sorted(p.name for p in d.iterdir())
    assert on_disk == sorted([c["file"] for c in m2["chunks"]] + ["manifest.json"])  # old partial removed
    assert buf.save(d)["chunks_written"] == 0  # nothing new
    loaded = SequenceReplay.from_dir(d)
    assert_same_content(buf, loaded)
    # saving the loaded buffer back appends as well
    fill(loaded, 1, length=6, start_id=35)
    assert loaded.save(d)["chunks_written"] == 2  # partial 4 grows into full + new partial 5


def test_incremental_save_after_wrap_reuses_partly_evicted_chunks(tmp_path):
    d = tmp_path / "replay"
    buf = make(capacity=20, chunk_rows=8)
    fill(buf, 3, length=6)  # 21 rows held 1..20: chunk 0 file holds rows 1..7, chunk 1 full, chunk 2 partial
    buf.save(d)
    fill(buf, 1, length=2, start_id=21)  # 24 rows, held 4..23: chunks 0 and 1 unchanged on disk
    m = buf.save(d)
    assert m["chunks_written"] == 1 and m["chunks"][0]["start"] == 1 and m["size"] == 20
    loaded = make(capacity=20, chunk_rows=8)
    loaded.load(d)
    assert_same_content(buf, loaded)
    assert loaded.oldest == 4


def test_kill_during_save_keeps_previous_manifest_valid(tmp_path, monkeypatch):
    d = tmp_path / "replay"
    buf = make(capacity=1000, chunk_rows=8)
    fill(buf, 2, length=6)
    buf.save(d)
    snapshot = make(capacity=1000, chunk_rows=8)
    snapshot.load(d)
    fill(buf, 3, length=6, start_id=14)

    def boom(*a, **k):
        raise KeyboardInterrupt("killed while writing the manifest")

    monkeypatch.setattr(replay_mod, "atomic_write_json", boom)
    with pytest.raises(KeyboardInterrupt):
        buf.save(d)
    monkeypatch.undo()
    again = make(capacity=1000, chunk_rows=8)
    again.load(d)
    assert_same_content(snapshot, again)


def test_load_rejects_bad_files_with_clear_errors(tmp_path):
    d = tmp_path / "replay"
    buf = make(capacity=100, chunk_rows=8)
    fill(buf, 2, length=6)
    m = buf.save(d)
    with pytest.raises(ValueError, match="manifest not found"):
        make().load(tmp_path / "nowhere")
    # layout mismatch
    with pytest.raises(ValueError, match="'vector'"):
        SequenceReplay(100, IMG, V + 1, A).load(d)
    # missing chunk
    first = d / m["chunks"][0]["file"]
    data = first.read_bytes()
    first.unlink()
    with pytest.raises(ValueError, match=first.name):
        make().load(d)
    # a pickle (with an object array) disguised as a chunk is refused, never unpickled
    np.save(open(first, "wb"), np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=first.name):
        make().load(d)
    first.write_bytes(pickle.dumps({"x": 1}))
    with pytest.raises(ValueError, match=first.name):
        make().load(d)
    first.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ValueError, match=first.name):
        make().load(d)
    first.write_bytes(data)
    make().load(d)
    # corrupt manifest
    (d / "manifest.json").write_text('{"format": "dreamer_sac.replay/1", "tot')
    with pytest.raises(ValueError, match="manifest.json"):
        make().load(d)


@pytest.mark.parametrize("algo", ["dreamer-sac", "dreamerv3"])
def test_train_terminal_fraction_reaches_the_world_model_batches(algo):
    """train.terminal_fraction is read by both world-model agents' shared sampling step."""
    import dreamer_sac
    from dreamer_sac.config import ConfigError

    cfg = dreamer_sac.make_config(algo, "debug", ["train.terminal_fraction=0.5"])
    agent = dreamer_sac.build_agent(cfg, "cpu")
    assert agent.terminal_fraction == 0.5 and dreamer_sac.build_agent(dreamer_sac.make_config(algo, "debug"), "cpu") \
        .terminal_fraction == 0.0
    calls = []

    class Spy:
        def sample(self, batch_size, seq_len, device, terminal_fraction=0.0, burn_in=0):
            calls.append((batch_size, seq_len, terminal_fraction, burn_in))
            raise StopIteration

    with pytest.raises(StopIteration):
        agent.world_model_step(Spy())
    assert calls == [(cfg.train.batch_size, cfg.train.seq_len, 0.5, 0)]
    with pytest.raises(ConfigError, match="terminal_fraction"):
        dreamer_sac.make_config(algo, "debug", ["train.terminal_fraction=1.5"])
