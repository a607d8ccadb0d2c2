"""The EVT3 decoder's two paths (numpy, and the compiled loop when numba is installed) against the word-by-word
reference: random streams cut at random points, with and without vector words, and the real bag's words."""

from __future__ import annotations

import numpy as np
import pytest

from evprep.sources import evt3
from evprep.sources.evt3 import CACHE_WORDS, Evt3Decoder, compiled_kernel, decode_per_word
from tests.evprep.sources.test_eventbag import EVT3_BAG, random_evt3, read_packets

PATHS = [pytest.param(False, id="numpy"), pytest.param(True, id="numba")]


def decoder(use_numba: bool) -> Evt3Decoder:
    if use_numba:
        pytest.importorskip("numba")
        assert compiled_kernel() is not None
    return Evt3Decoder(640, 480, use_numba=use_numba)


def plain_evt3(rng: np.random.Generator, n: int) -> np.ndarray:
    """Words without vector codes (the real bags' kind), with rollovers, ignored, undefined and outside words."""
    codes = rng.choice([0, 2, 6, 8, 7, 9, 10, 14, 15, 1, 12], n,
                       p=[.25, .3, .2, .1, .02, .02, .02, .02, .02, .03, .02])
    payload = rng.integers(0, 4096, n)
    coords = np.isin(codes, [0, 2])
    payload[coords] = rng.integers(0, 700, coords.sum()) | (rng.integers(0, 2, coords.sum()) << 11)
    return ((codes << 12) | payload).astype(np.uint16)


def decode_in_parts(dec: Evt3Decoder, words: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    parts = [dec.decode(p) for p in np.split(words, cuts)]
    return np.stack([np.concatenate([getattr(p, f) for p in parts]).astype(np.int64) for f in "txyp"], 1)


def expected_counts(words: np.ndarray, ref: np.ndarray) -> dict[str, int]:
    code = words >> 12
    first_high = int(np.flatnonzero(code == 8)[0])
    start = first_high + int(np.flatnonzero(code[first_high:] == 6)[0]) + 1
    return {"evt3_words_undefined": int(np.isin(code[start:], [1, 11, 12, 13]).sum()),
            "evt3_words_before_time": start}


@pytest.mark.parametrize("use_numba", PATHS)
@pytest.mark.parametrize("make", [plain_evt3, random_evt3], ids=["no-vectors", "vectors"])
def test_both_paths_equal_the_per_word_decoder_across_cuts(use_numba, make):
    rng = np.random.default_rng(7)
    for _ in range(20):
        words = make(rng, 5000)
        ref = decode_per_word(words, 640, 480)
        dec = decoder(use_numba)
        got = decode_in_parts(dec, words, np.sort(rng.integers(0, len(words), 6)))
        assert len(ref) > 500 and np.array_equal(got, ref)
        counts = expected_counts(words, ref)
        assert {k: dec.counts[k] for k in counts} == counts
        assert dec.counts["events_out_of_bounds"] > 0  # rows ≥ 480 occur: the bounds are exercised


@pytest.mark.parametrize("use_numba", PATHS)
def test_no_vector_stream_longer_than_a_cache_piece_with_rollovers(use_numba):
    """Monotone times with real rollovers (TIME_HIGH wrapping 4095 → 0) over several numpy pieces."""
    rng = np.random.default_rng(3)
    n_events = 3 * CACHE_WORDS
    highs = (np.arange(n_events) // 7) % 4096  # wraps 4095 → 0: a fall by more than 10, a rollover
    group = np.stack([(8 << 12) | highs, (6 << 12) | rng.integers(0, 4096, n_events),
                      rng.integers(0, 480, n_events), (2 << 12) | rng.integers(0, 4096, n_events)], 1)
    words = group.reshape(-1).astype(np.uint16)
    ref = decode_per_word(words, 640, 480)
    got = decode_in_parts(decoder(use_numba), words, np.array([5, CACHE_WORDS + 11, 2 * CACHE_WORDS]))
    assert np.array_equal(got, ref) and ref[-1, 0] >= 1 << 24  # the rollover unfolded


@pytest.mark.parametrize("use_numba", PATHS)
def test_both_paths_carry_the_same_state(use_numba):
    rng = np.random.default_rng(11)
    words = random_evt3(rng, 3000)
    mine, numpy_only = decoder(use_numba), Evt3Decoder(640, 480, use_numba=False)
    for part in np.split(words, [700, 1500]):
        mine.decode(part)
        numpy_only.decode(part)
        assert {k: v for k, v in vars(mine).items() if not k.startswith("_")} == \
            {k: v for k, v in vars(numpy_only).items() if not k.startswith("_") and k != "use_numba"} | \
            {"use_numba": use_numba}


@pytest.mark.parametrize("use_numba", PATHS)
def test_real_bag_words_decode_like_the_reference(use_numba):
    words = np.concatenate([m.payload for m in read_packets(EVT3_BAG)]).view("<u2")
    assert not np.isin(words >> 12, [3, 4, 5]).any()  # the plain paths are the ones the real bag takes
    ref = decode_per_word(words, 640, 480)
    dec = decoder(use_numba)
    got = decode_in_parts(dec, words, np.arange(1, len(words), 1 << 20))
    assert len(got) == 343_474 and np.array_equal(got, ref)
    assert dec.counts == {"evt3_words_undefined": 0, "events_out_of_bounds": 0, "evt3_words_before_time": 2}


def test_without_numba_the_numpy_path_decodes(monkeypatch):
    monkeypatch.setattr(evt3, "compiled_kernel", lambda: None)
    words = plain_evt3(np.random.default_rng(5), 2000)
    got = decode_in_parts(Evt3Decoder(640, 480), words, np.array([900]))
    assert np.array_equal(got, decode_per_word(words, 640, 480))
