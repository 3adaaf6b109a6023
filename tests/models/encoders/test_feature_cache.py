"""The content-hash feature cache: persistence, counts, deduplication, bad folders; and encoding the
frames of a real synced dataset through it, decoding only what is not cached."""

import json
from pathlib import Path

import numpy as np
import pytest

from models.encoders import cache as fc
from models.encoders.cache import (
    FeatureCache,
    FeatureCacheError,
    array_key,
    encode_cached,
    encode_episode_ticks,
    item_key,
)


class CountingEncoder:
    """A cheap stand-in with the encoder interface: per-channel means and spreads of a frame
    (or a string's byte statistics), counting every call and item."""

    def __init__(self, name: str = "counting", batch_size: int = 4):
        self.name, self.dim, self.batch_size = name, 6, batch_size
        self.calls: list[int] = []

    def encode(self, items) -> np.ndarray:
        self.calls.append(len(items))
        out = []
        for x in items:
            a = np.frombuffer(x.encode(), np.uint8).reshape(-1, 1) if isinstance(x, str) else np.asarray(x)
            a = a.reshape(-1, a.shape[-1]).astype(np.float32)
            out.append(np.resize(np.concatenate([a.mean(0), a.std(0)]), 6))
        return np.stack(out).astype(np.float32)

    @property
    def encoded(self) -> int:
        return sum(self.calls)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (8, 10, 3), dtype=np.uint8) for _ in range(n)]


def test_keys_depend_on_bytes_shape_and_dtype():
    x = np.arange(12, dtype=np.uint8)
    assert array_key(x) == array_key(x.copy()) == item_key(x)
    assert len({array_key(x), array_key(x.reshape(3, 4)), array_key(x.astype(np.int8)), array_key(x[::-1])}) == 4
    assert array_key(x.reshape(3, 4).T) == array_key(np.ascontiguousarray(x.reshape(3, 4).T))
    assert item_key("push") != item_key("pull") and item_key("push") == item_key("push")


def test_features_survive_a_new_process_and_count_hits_and_misses(tmp_path):
    c = FeatureCache(tmp_path / "c", "enc", 3)
    assert len(c) == 0
    assert c.put_many(["a", "b"], np.array([[1, 2, 3], [4, 5, 6]], np.float32)) == 2
    assert c.put_many(["b", "c", "c"], np.array([[9, 9, 9], [7, 8, 9], [0, 0, 0]], np.float32)) == 1
    again = FeatureCache(tmp_path / "c", "enc", 3)  # what a restarted process sees
    assert len(again) == 3 and "c" in again and "z" not in again
    found, x = again.get_many(["c", "z", "a", "b"])
    assert found.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(x, [[7, 8, 9], [0, 0, 0], [1, 2, 3], [4, 5, 6]])  # b kept its first value
    assert (again.last_hits, again.last_misses) == (3, 1)
    m = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert m["encoder"] == "enc" and m["dim"] == 3 and m["entries"]["a"][1] == 0
    assert len(list((tmp_path / "c").glob("shard-*.npy"))) == 2  # one append-only shard per write


def test_two_writers_on_one_folder_keep_both_sets(tmp_path):
    a, b = FeatureCache(tmp_path, "enc", 2), FeatureCache(tmp_path, "enc", 2)
    a.put_many(["x"], np.ones((1, 2), np.float32))
    b.put_many(["y"], np.zeros((1, 2), np.float32))  # b merges a's manifest before writing its own
    assert len(FeatureCache(tmp_path, "enc", 2)) == 2
    assert a.get_many(["y"])[0].all()


def test_a_mismatched_or_corrupt_folder_is_named_not_used(tmp_path):
    FeatureCache(tmp_path, "efficientnet-lite0@96px", 1280).put_many(["k"], np.zeros((1, 1280), np.float32))
    with pytest.raises(FeatureCacheError, match=r"manifest.json: holds features of encoder 'efficientnet-lite0@96px'"):
        FeatureCache(tmp_path, "efficientnet-lite0@64px", 1280)
    with pytest.raises(FeatureCacheError, match=r"\(dim 1280\), expected 'efficientnet-lite0@96px' \(dim 384\)"):
        FeatureCache(tmp_path, "efficientnet-lite0@96px", 384)
    manifest = tmp_path / "manifest.json"
    good = manifest.read_text()
    manifest.write_text(good[:-10])
    with pytest.raises(FeatureCacheError, match=rf"{manifest}: not valid JSON"):
        FeatureCache(tmp_path, "efficientnet-lite0@96px", 1280)
    manifest.write_text(json.dumps({"encoder": "x"}))
    with pytest.raises(FeatureCacheError, match="expected an object with format, encoder, dim and entries"):
        FeatureCache(tmp_path, "x", 1280)
    manifest.write_text(good)
    for shard in tmp_path.glob("shard-*.npy"):
        shard.unlink()
    c = FeatureCache(tmp_path, "efficientnet-lite0@96px", 1280)
    with pytest.raises(FeatureCacheError, match=r"names shard shard-.*\.npy, which is missing"):
        c.get_many(["k"])


def test_puts_of_the_wrong_shape_or_non_finite_values_are_refused(tmp_path):
    c = FeatureCache(tmp_path, "enc", 3)
    with pytest.raises(ValueError, match=r"features of shape \(2, 4\), expected \(2, 3\)"):
        c.put_many(["a", "b"], np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match="not all finite"):
        c.put_many(["a"], np.full((1, 3), np.nan, np.float32))
    assert len(c) == 0 and not (tmp_path / "manifest.json").exists()


def test_a_second_call_encodes_nothing_and_identical_items_are_encoded_once(tmp_path):
    enc = CountingEncoder(batch_size=4)
    cache = FeatureCache.for_encoder(tmp_path, enc)
    frames = _frames(7)
    items = [frames[0], frames[0].copy(), *frames[1:], frames[3].copy()]  # 9 items, 7 distinct
    first = encode_cached(items, enc, cache)
    assert first.shape == (9, 6) and first.dtype == np.float32
    assert enc.calls == [4, 3]  # distinct items only, in the encoder's batches
    assert (cache.last_hits, cache.last_misses) == (0, 7)
    np.testing.assert_array_equal(first, enc.encode(items))
    enc.calls.clear()
    again = encode_cached(items[::-1], enc, FeatureCache.for_encoder(tmp_path, enc))
    assert enc.calls == [] and np.array_equal(again, first[::-1])
    more = encode_cached([*_frames(2, seed=5), frames[2]], enc, cache)  # one new batch for the 2 new frames
    assert enc.calls == [2] and np.array_equal(more[2], first[3])
    assert (cache.last_hits, cache.last_misses) == (1, 2) and len(cache) == 9


def test_texts_are_cached_like_frames(tmp_path):
    enc = CountingEncoder("text-counting")
    cache = FeatureCache.for_encoder(tmp_path, enc)
    a = encode_cached(["push", "pull", "push"], enc, cache)
    assert enc.encoded == 2 and np.array_equal(a[0], a[2])
    encode_cached(["pull"], enc, cache)
    assert enc.encoded == 2


def test_an_encoder_and_a_cache_that_do_not_match_are_refused(tmp_path):
    with pytest.raises(
        ValueError, match=r"encoder 'counting' \(dim 6\) does not match the cache .* \('other', dim 6\)"
    ):
        encode_cached(_frames(1), CountingEncoder(), FeatureCache(tmp_path, "other", 6))


def test_flushes_keep_finished_batches_when_a_run_dies(tmp_path):
    enc = CountingEncoder(batch_size=2)
    real = enc.encode

    def dying(items):
        if len(enc.calls) == 2:
            raise KeyboardInterrupt
        return real(items)

    enc.encode = dying
    with pytest.raises(KeyboardInterrupt):
        encode_cached(_frames(6), enc, FeatureCache.for_encoder(tmp_path, enc), flush_every=2)
    assert len(FeatureCache.for_encoder(tmp_path, enc)) == 4


@pytest.fixture(scope="module")
def synced(tiny_dataset, tmp_path_factory) -> Path:
    from assets.episodes.ingest import ingest

    rep = ingest([tiny_dataset / "ur5"], tmp_path_factory.mktemp("synced"))
    return Path(rep.datasets["ur5"]["path"])


def _lengths(ds: Path) -> dict[int, int]:
    from assets.episodes.frame_reader import episode_row

    n = json.loads((ds / "meta/info.json").read_text())["total_episodes"]
    return {e: int(episode_row(ds, e)["length"]) for e in range(n)}


def test_episode_ticks_decode_and_encode_once_then_never(synced, tmp_path, monkeypatch):
    from assets.episodes.frame_reader import read_tick_frames

    lengths = _lengths(synced)
    requests = {e: np.arange(0, n, 3) for e, n in lengths.items()}
    requests[1] = np.array([0, 0, 5, 2])  # repeats and any order
    enc = CountingEncoder(batch_size=16)
    cache = FeatureCache.for_encoder(tmp_path, enc)
    done: list[int] = []
    out = encode_episode_ticks(synced, requests, enc, cache, progress=done.append, group_frames=8)
    assert sorted(out) == sorted(requests) and sum(done) == sum(len(t) for t in requests.values())
    for e, t in requests.items():
        assert out[e].shape == (len(t), 6)
        np.testing.assert_array_equal(out[e], enc.encode(read_tick_frames(synced, e, t)))
    distinct = {array_key(f) for e, t in requests.items() for f in read_tick_frames(synced, e, t)}
    enc.calls.clear()
    assert cache.rows_written == len(distinct) == len(cache)
    decoded = []
    monkeypatch.setattr(fc, "read_tick_frames", lambda *a: decoded.append(a) or read_tick_frames(*a))
    fresh = FeatureCache.for_encoder(tmp_path, enc)  # a restarted process
    again = encode_episode_ticks(synced, requests, enc, fresh)
    assert enc.calls == [] and decoded == [] and fresh.rows_written == 0
    assert (fresh.last_hits, fresh.last_misses) == (sum(len(t) for t in requests.values()), 0)
    assert all(np.array_equal(again[e], out[e]) for e in requests)
    more = encode_episode_ticks(synced, {0: np.arange(lengths[0])}, enc, fresh)  # only the new ticks decoded
    assert [list(a[2]) for a in decoded] == [[t for t in range(lengths[0]) if t % 3]]
    assert fresh.last_misses == enc.encoded <= lengths[0] - len(requests[0])
    np.testing.assert_array_equal(more[0][::3], out[0])


def test_episode_ticks_through_the_real_image_encoder(synced, tmp_path):
    from assets.episodes.frame_reader import read_tick_frames
    from models.encoders.frozen import ImageEncoder

    enc = ImageEncoder(64, batch_size=8)
    cache = FeatureCache.for_encoder(tmp_path, enc)
    ticks = np.array([0, 4, 9])
    out = encode_episode_ticks(synced, {1: ticks}, enc, cache)
    assert out[1].shape == (3, 1280) and cache.last_misses == 3
    np.testing.assert_allclose(out[1], enc.encode(read_tick_frames(synced, 1, ticks)), atol=1e-4)
    assert (tmp_path / "efficientnet-lite0@64px" / "manifest.json").is_file()
    with pytest.raises(FeatureCacheError, match="efficientnet-lite0@64px"):
        FeatureCache(tmp_path / "efficientnet-lite0@64px", ImageEncoder(96).name, 1280)
