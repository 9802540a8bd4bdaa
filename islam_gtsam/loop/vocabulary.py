"""A flat binary bag-of-words vocabulary for ORB, trained on the sequence's own frames.

Words are cluster centres of k-majority (k-means for binary vectors under the Hamming
distance: assign each descriptor to its nearest centre, then each centre bit becomes the
majority bit of its members), seeded with k-means++ on a sample of the descriptors. A frame
becomes an L1-normalized tf-idf vector (DBoW2's weighting, idf = log(F / F_w) over the F
training frames); two frames score s = sum_w min(a_w, b_w) = 1 - ||a - b||_1 / 2, DBoW2's L1
score, in [0, 1].

Training on the sequence itself (offline, before the PVGO solve) needs no shipped vocabulary
file and adapts the words to the scene; docs/loop.md measures it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from islam_gtsam.errors import IslamError
from islam_gtsam.loop.features import hamming_knn

log = logging.getLogger(__name__)

KMEANSPP_SAMPLES = 4000


def unpack_bits(descriptors: np.ndarray) -> np.ndarray:
    """[N, 32] uint8 -> [N, 256] float32 of 0/1."""
    return np.unpackbits(np.asarray(descriptors, np.uint8), axis=1).astype(np.float32)


def hamming_to_words(bits: np.ndarray, word_bits: np.ndarray) -> np.ndarray:
    """Hamming distances [N, K] of unpacked descriptors bits [N, 256] to words [K, 256] (float32, exact)."""
    return bits.sum(1)[:, None] + word_bits.sum(1)[None] - 2.0 * (bits @ word_bits.T)


def nearest_words(descriptors: np.ndarray, packed_words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index [N] int64, Hamming distance [N] int32) of the nearest word of each descriptor [N, 32] uint8
    among packed_words [K, 32] uint8 (features.hamming_knn: brute force, the lowest index on ties, as
    np.argmin of hamming_to_words, tested; several times faster and it releases the GIL)."""
    if descriptors.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int32)
    dist, idx = hamming_knn(descriptors, packed_words, 1)
    return idx[:, 0], dist[:, 0]


def pack_words(word_bits: np.ndarray) -> np.ndarray:
    """Words [K, 256] of 0/1 -> [K, 32] uint8 (the descriptors' own layout, np.unpackbits' inverse)."""
    return np.packbits(np.asarray(word_bits) > 0.5, axis=1)


@dataclass(frozen=True)
class Vocabulary:
    """words: [K, 256] float32 0/1 bits; idf: [K] float64 inverse document frequency."""

    words: np.ndarray
    idf: np.ndarray

    @property
    def size(self) -> int:
        return int(self.words.shape[0])

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """Word index [N] of each descriptor [N, 32] uint8 (the nearest word, lowest index on ties)."""
        return nearest_words(descriptors, pack_words(self.words))[0]

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """L1-normalized tf-idf vector [K] float32 of a frame's descriptors (zeros when none)."""
        return bow_vector(self.assign(descriptors), self.idf)


def bow_vector(word_ids: np.ndarray, idf: np.ndarray) -> np.ndarray:
    """tf-idf of word occurrences word_ids [N] with idf [K], L1-normalized -> [K] float32."""
    v = np.bincount(word_ids, minlength=idf.shape[0]).astype(np.float64) * idf
    total = v.sum()
    return (v / total if total > 0 else v).astype(np.float32)


def train_vocabulary(
    descriptors_per_frame: list[np.ndarray], num_words: int, iterations: int, max_samples: int, rng: np.random.Generator
) -> Vocabulary:
    """k-majority words from a sample of the frames' descriptors, and idf over those frames.

    descriptors_per_frame: one [N_f, 32] uint8 array per frame.
    """
    return _with_idf(
        train_words(descriptors_per_frame, num_words, iterations, max_samples, rng), descriptors_per_frame
    )[0]


def train_words(
    descriptors_per_frame: list[np.ndarray], num_words: int, iterations: int, max_samples: int, rng: np.random.Generator
) -> np.ndarray:
    """The k-majority words [K, 256] float32 bits (train_vocabulary without the idf)."""
    if num_words < 2:
        raise IslamError(f"loop.vocabulary_words must be >= 2, got {num_words}")
    all_desc = [d for d in descriptors_per_frame if d.shape[0]]
    if not all_desc:
        raise IslamError("no frame has ORB features; the vocabulary cannot be trained")
    pool = np.concatenate(all_desc)
    if pool.shape[0] > max_samples:
        pool = pool[rng.choice(pool.shape[0], size=max_samples, replace=False)]
    bits = unpack_bits(pool)
    k = min(num_words, bits.shape[0])
    # k-means++ seeding on a subsample: it is sequential in k, so it runs on at most
    # KMEANSPP_SAMPLES descriptors; the k-majority iterations then use the whole sample.
    seed_pool = (
        bits if bits.shape[0] <= KMEANSPP_SAMPLES else bits[rng.choice(bits.shape[0], KMEANSPP_SAMPLES, replace=False)]
    )
    words = _kmeanspp(seed_pool, k, rng)
    pool_packed = np.packbits(bits > 0.5, axis=1)
    for _ in range(max(0, iterations)):
        assign, dist_min = nearest_words(pool_packed, pack_words(words))
        counts = np.bincount(assign, minlength=k).astype(np.float32)
        members = sparse.csr_matrix(
            (np.ones(assign.size, np.float32), (assign, np.arange(assign.size))), shape=(k, assign.size)
        )
        sums = np.asarray(members @ bits)
        filled = counts > 0
        new = words.copy()
        new[filled] = (sums[filled] / counts[filled, None] > 0.5).astype(np.float32)
        # An empty cluster takes the descriptor farthest from its centre (keeps all words used).
        if (~filled).any():
            far = np.argsort(-dist_min)[: int((~filled).sum())]
            new[~filled] = bits[far]
        if np.array_equal(new, words):
            break
        words = new
    log.debug("vocabulary: %d words from %d descriptors", k, bits.shape[0])
    return words


def _with_idf(words: np.ndarray, descriptors_per_frame: list[np.ndarray]) -> tuple[Vocabulary, list[np.ndarray]]:
    """The vocabulary of these words with idf over the frames, and each frame's word ids (assigned once)."""
    k = words.shape[0]
    packed = pack_words(words)
    word_ids = [nearest_words(d, packed)[0] for d in descriptors_per_frame]
    present = np.zeros(k)
    for w in word_ids:
        if w.size:
            present[np.unique(w)] += 1
    frames = max(1, sum(1 for w in word_ids if w.size))
    return Vocabulary(words, np.log(frames / np.maximum(present, 1.0))), word_ids


def frame_vectors(
    descriptors_per_frame: list[np.ndarray], num_words: int, iterations: int, max_samples: int, rng: np.random.Generator
) -> tuple[Vocabulary, np.ndarray]:
    """train_vocabulary on these frames and their tf-idf vectors [F, K] float32, every frame's descriptors
    assigned to the words once (the same as vocab.transform of each frame, at half the cost)."""
    vocab, word_ids = _with_idf(
        train_words(descriptors_per_frame, num_words, iterations, max_samples, rng), descriptors_per_frame
    )
    return vocab, np.stack([bow_vector(w, vocab.idf) for w in word_ids]).reshape(len(word_ids), vocab.size)


def _kmeanspp(bits: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding under the Hamming distance: [k, 256] float32 centres."""
    n = bits.shape[0]
    centres = [int(rng.integers(n))]
    d2 = hamming_to_words(bits, bits[centres]).ravel() ** 2
    for _ in range(1, k):
        total = d2.sum()
        nxt = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres.append(nxt)
        d2 = np.minimum(d2, hamming_to_words(bits, bits[[nxt]]).ravel() ** 2)
    return bits[centres].copy()


def similarity(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """DBoW2's L1 score of a query [K] against database rows [F, K] -> [F] in [0, 1]."""
    if database.shape[0] == 0:
        return np.zeros(0, np.float32)
    return np.minimum(database, query[None]).sum(axis=1)
