"""Item-sequence data sets: RS, CUT-1, CUT-2 generators, file IO, test sets.

Zhao et al., section 4.2 ("Training and Test Set"): sequences are drawn from
the item set until their total volume reaches the bin volume (**RS**), or made
by cutting the bin into items of the set (*cutting stock*) so that a perfect
packing exists; **CUT-1** orders the pieces by the Z of their FLB corner,
**CUT-2** by stacking dependency. 2000 test sequences per kind.
Section 5.4: non-unit items are rounded up to the grid; their real size is
kept in :attr:`SequenceSet.true_sizes` so utilization uses the true volume.

All generation happens on the item set's unit lattice (10 units per bin side,
20 for non-unit), so a seed gives the *same physical sequences* at every bin
size: the 100^3 test sets are the 10^3 ones scaled by 10. Sequence ``i`` uses
its own stream ``SeedSequence(seed).spawn(count)[i]`` and does not depend on
``count``. With the same seed, CUT-1 and CUT-2 cut identical pieces and differ
only in order.

Transfer kinds (:data:`TRANSFER_KINDS`, distributions no shipped model was trained on):
**rs64** is RS on the 64-type set (sides 2..5 units), **rs-skew** RS whose type ``t`` is
drawn with probability proportional to ``volume(t) ** -1`` (small boxes much more likely),
and **guillotine** cuts the bin to a target piece count by splitting the largest piece at a
random position (sides up to the whole bin), in CUT-2 (stacking-dependency) order.

**mix** (:data:`MIX_KINDS`) is for training on several distributions at once (domain
randomization): each sequence comes from one of the six kinds above, drawn uniformly from
its own stream. A model trained on it has seen the transfer kinds, so on their test sets it
is no longer a transfer measurement, only a held-out one.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from bpp3d.io import atomic_write

from .items import get_spec, item_set_units, units_to_grid

__all__ = [
    "DatasetError",
    "GENERATOR_VERSION",
    "KINDS",
    "ALL_KINDS",
    "MIX_KINDS",
    "GENERATED_KINDS",
    "TRAIN_KINDS",
    "TRANSFER_KINDS",
    "SequenceSet",
    "TEST_SET_COUNT",
    "TEST_SET_SEEDS",
    "build_shipped_test_sets",
    "cache_dir",
    "generate",
    "generate_cut",
    "generate_rs",
    "rs_skew_weights",
    "load",
    "save",
    "save_pt",
    "test_set",
    "validate_items",
]

KINDS = ("rs", "cut1", "cut2")
#: Distributions no shipped model was trained on (``bpp3d evaluate --suite transfer``).
TRANSFER_KINDS = ("rs64", "rs-skew", "guillotine")
ALL_KINDS = KINDS + TRANSFER_KINDS
#: The kinds a ``mix`` sequence is drawn from, uniformly.
MIX_KINDS = ALL_KINDS
#: Every kind :func:`generate` draws: the six, and their mixture.
GENERATED_KINDS = ALL_KINDS + ("mix",)
#: What ``bpp3d train`` draws from: the three of the paper, or their mixture with the transfer
#: kinds (``mix``).
TRAIN_KINDS = KINDS + ("mix",)
#: rs-skew: P(type) proportional to volume ** -RS_SKEW_ALPHA.
RS_SKEW_ALPHA = 1.0
#: guillotine: the piece count of a sequence is uniform in this range (inclusive).
GUILLOTINE_PIECES = (10, 40)
#: Bump when a generator's output changes; it is part of cache file names.
GENERATOR_VERSION = 1
#: Test-set seeds (section 4.2 test sets); non-unit sets use seed + 100.
TEST_SET_SEEDS = {"rs": 2026, "cut1": 2027, "cut2": 2028,
                  "rs64": 2029, "rs-skew": 2030, "guillotine": 2031}
NONUNIT_SEED_OFFSET = 100
TEST_SET_COUNT = 2000
BIN_SIDE_MIN, BIN_SIDE_MAX = 5, 200


class DatasetError(ValueError):
    """A data set is malformed or does not fit its bin (one-line message)."""


@dataclass
class SequenceSet:
    """Item sequences for one bin size.

    ``sequences[i]`` is an (n_i, 3) int32 array of grid sizes (l, w, h).
    ``true_sizes`` (non-unit items only, section 5.4) holds the real sizes in
    grid cells, (n_i, 3) float64, each <= the rounded-up grid size.
    """

    bin_size: tuple[int, int, int]
    sequences: list[np.ndarray]
    true_sizes: list[np.ndarray] | None = None
    kind: str = "external"
    seed: int | None = None

    def __post_init__(self) -> None:
        self.bin_size = tuple(int(v) for v in self.bin_size)  # type: ignore[assignment]

    def __len__(self) -> int:
        return len(self.sequences)

    def __getitem__(self, i):
        if isinstance(i, slice):
            ts = self.true_sizes[i] if self.true_sizes is not None else None
            return SequenceSet(self.bin_size, self.sequences[i], ts, self.kind, self.seed)
        return self.sequences[i]

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.sequences)

    def true_volumes(self, i: int) -> np.ndarray:
        """Real volume of every item of sequence ``i`` (float64), for utilization."""
        src = self.true_sizes[i] if self.true_sizes is not None else self.sequences[i]
        return np.prod(np.asarray(src, dtype=np.float64), axis=1)

    @property
    def bin_volume(self) -> int:
        L, W, H = self.bin_size
        return L * W * H


# --------------------------------------------------------------------------- validation


def _fmt(v) -> str:
    vals = [int(x) if float(x).is_integer() else float(x) for x in np.asarray(v).tolist()]
    return "(" + ", ".join(map(str, vals)) + ")"


def _check_bin(bin_size, exc=ValueError) -> tuple[int, int, int]:
    try:
        b = tuple(int(v) for v in bin_size)
        ok = len(b) == 3 and all(float(v) == int(v) for v in bin_size)
    except (TypeError, ValueError):
        ok, b = False, ()
    if not ok or any(not BIN_SIDE_MIN <= v <= BIN_SIDE_MAX for v in b):
        raise exc(
            f"bin size must be three integers in {BIN_SIDE_MIN}..{BIN_SIDE_MAX}, got {bin_size!r}"
        )
    return b  # type: ignore[return-value]


def validate_items(seqset: SequenceSet) -> None:
    """Check every item fits the bin; raise :class:`DatasetError` naming the first bad item.

    An item fits if ``h <= H`` and either ``l <= L, w <= W`` or, rotated by 90
    degrees about z, ``w <= L, l <= W``. Sizes must be positive integers and
    sequences non-empty; true sizes (if any) must be positive and <= grid size.
    """
    L, W, H = _check_bin(seqset.bin_size, DatasetError)
    if len(seqset.sequences) == 0:
        raise DatasetError("data set has no sequences")
    if seqset.true_sizes is not None and len(seqset.true_sizes) != len(seqset.sequences):
        raise DatasetError(
            f"true_sizes has {len(seqset.true_sizes)} sequences, expected {len(seqset.sequences)}"
        )
    for si, seq in enumerate(seqset.sequences):
        a = np.asarray(seq)
        if a.ndim != 2 or a.shape[1] != 3:
            raise DatasetError(f"sequence {si}: expected an (n, 3) array, got shape {a.shape}")
        if a.shape[0] == 0:
            raise DatasetError(f"sequence {si}: empty sequence")
        if not np.issubdtype(a.dtype, np.integer):
            if not np.issubdtype(a.dtype, np.number):
                raise DatasetError(f"sequence {si}: sizes are not numbers")
            nonint = ~np.all(np.isfinite(a) & (a == np.round(a)), axis=1)
            if nonint.any():
                j = int(np.argmax(nonint))
                raise DatasetError(f"sequence {si} item {j}: size {_fmt(a[j])} is not integer")
        bad = np.any(a <= 0, axis=1)
        if bad.any():
            j = int(np.argmax(bad))
            raise DatasetError(f"sequence {si} item {j}: size {_fmt(a[j])} is not positive")
        l, w, h = a[:, 0], a[:, 1], a[:, 2]
        fits = (h <= H) & (((l <= L) & (w <= W)) | ((w <= L) & (l <= W)))
        if not fits.all():
            j = int(np.argmin(fits))
            raise DatasetError(
                f"sequence {si} item {j}: size {_fmt(a[j])} does not fit the bin {_fmt((L, W, H))}"
            )
        if seqset.true_sizes is not None:
            t = np.asarray(seqset.true_sizes[si], dtype=np.float64)
            if t.shape != a.shape:
                raise DatasetError(
                    f"sequence {si}: true sizes shape {t.shape} differs from sizes {a.shape}"
                )
            badt = ~np.all(np.isfinite(t) & (t > 0) & (t <= a + 1e-9), axis=1)
            if badt.any():
                j = int(np.argmax(badt))
                raise DatasetError(
                    f"sequence {si} item {j}: true size {_fmt(t[j])} not in (0, {_fmt(a[j])}]"
                )


# --------------------------------------------------------------------------- generators


def _streams(seed: int | None, count: int) -> list[np.random.Generator]:
    """One independent generator per sequence; stream i does not depend on count."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(count)]


def _finish(units: list[np.ndarray], name: str, bin_size, kind: str, seed) -> SequenceSet:
    spec = get_spec(name)
    if units:
        flat = np.concatenate(units)
        grid, true = units_to_grid(flat, name, bin_size)
    else:  # still validates the bin against the set
        grid, true = units_to_grid(np.zeros((0, 3), np.int32), name, bin_size)
    cuts = np.cumsum([len(u) for u in units])[:-1]
    seqs = np.split(grid, cuts) if units else []
    trues = (np.split(true, cuts) if units else []) if not spec.exact else None
    return SequenceSet(tuple(bin_size), seqs, trues, kind, seed)


def rs_skew_weights(item_set: str = "125", alpha: float = RS_SKEW_ALPHA) -> np.ndarray:
    """Type probabilities of rs-skew: proportional to ``volume ** -alpha`` over the set's
    types in :func:`~bpp3d.core.items.item_set_units` order (alpha 0: uniform RS)."""
    vols = np.prod(item_set_units(item_set).astype(np.float64), axis=1)
    w = vols ** -float(alpha)
    return w / w.sum()


def generate_rs(
    count: int,
    bin_size,
    seed: int | None,
    item_set: str = "125",
    nonunit: bool = False,
    weights=None,
) -> SequenceSet:
    """RS sequences (section 4.2): items drawn uniformly from the set until the
    total (true) volume is >= the bin volume. ``nonunit=True`` uses the
    non-unit set (section 5.4). ``weights`` (one probability per type, in
    :func:`~bpp3d.core.items.item_set_units` order) draws types with those
    probabilities instead of uniformly (rs-skew, :func:`rs_skew_weights`)."""
    name = "nonunit" if nonunit else item_set
    b = _check_bin(bin_size)
    spec = get_spec(name)
    units_to_grid(np.ones((1, 3), np.int32), name, b)  # fail fast on a bad bin
    types = item_set_units(name)
    vols = np.prod(types.astype(np.int64), axis=1)
    target = spec.divisions**3  # bin volume in lattice units
    if weights is None:
        mean_vol = vols.mean()

        def draw(rng, k):
            return rng.integers(0, len(types), size=k)
    else:
        p = np.asarray(weights, dtype=np.float64)
        if p.shape != (len(types),) or np.any(p < 0) or not np.isfinite(p).all() or p.sum() <= 0:
            raise ValueError(f"weights must be {len(types)} non-negative numbers, one per type")
        p = p / p.sum()
        mean_vol = float(p @ vols)

        def draw(rng, k):
            return rng.choice(len(types), size=k, p=p)
    chunk = max(8, int(np.ceil(1.5 * target / mean_vol)))
    out = []
    for rng in _streams(seed, count):
        idx = draw(rng, chunk)
        cum = np.cumsum(vols[idx])
        while cum[-1] < target:
            more = draw(rng, chunk)
            idx = np.concatenate([idx, more])
            cum = np.cumsum(vols[idx])
        n = int(np.searchsorted(cum, target)) + 1  # first prefix with volume >= target
        out.append(types[idx[:n]])
    return _finish(out, name, b, "rs", seed)


class _Uniforms:
    """Batched uniform draws (rng.random per call is slow in Python loops)."""

    __slots__ = ("rng", "buf", "i")

    def __init__(self, rng: np.random.Generator, n: int = 256):
        self.rng, self.buf, self.i = rng, rng.random(n), 0

    def randint(self, n: int) -> int:
        """Uniform integer in [0, n)."""
        if self.i >= len(self.buf):
            self.buf, self.i = self.rng.random(len(self.buf)), 0
        u = self.buf[self.i]
        self.i += 1
        return min(int(u * n), n - 1)


def _cut_pieces(u: _Uniforms, n: int, lo: int, hi: int) -> np.ndarray:
    """Guillotine-cut an n^3 lattice box until every side is in [lo, hi].

    Returns (k, 6) int32 rows ``x, y, z, l, w, h``. Each step splits a piece
    along an axis chosen uniformly among its too-long sides (> hi), at a
    uniform lattice position leaving both parts >= lo.
    """
    stack = [(0, 0, 0, n, n, n)]
    done = []
    while stack:
        p = stack.pop()
        big = [a for a in range(3) if p[3 + a] > hi]
        if not big:
            done.append(p)
            continue
        a = big[u.randint(len(big))] if len(big) > 1 else big[0]
        side = p[3 + a]
        k = lo + u.randint(side - 2 * lo + 1)
        q1, q2 = list(p), list(p)
        q1[3 + a] = k
        q2[a] += k
        q2[3 + a] = side - k
        stack.append(tuple(q1))
        stack.append(tuple(q2))
    return np.array(done, dtype=np.int32)


def _guillotine_pieces(u: _Uniforms, n: int, pieces: tuple[int, int]) -> np.ndarray:
    """Guillotine-cut an n^3 lattice box into a target number of pieces.

    The target is uniform in ``pieces`` (inclusive, capped at n^3). Each step
    splits the largest piece (by volume; the first such in cutting order) along
    an axis chosen uniformly among its sides >= 2, at a uniform lattice position
    (both parts >= 1). Returns (k, 6) int32 rows ``x, y, z, l, w, h`` that tile
    the box exactly; sides range over 1..n (not the item set's range).
    """
    lo, hi = (int(v) for v in pieces)
    if not 1 <= lo <= hi:
        raise ValueError(f"pieces must be a range 1 <= lo <= hi, got {pieces!r}")
    target = min(lo + u.randint(hi - lo + 1), n**3)
    done = [(0, 0, 0, n, n, n)]
    while len(done) < target:
        vols = [p[3] * p[4] * p[5] for p in done]
        i = int(np.argmax(vols))
        p = done[i]
        axes = [a for a in range(3) if p[3 + a] >= 2]
        a = axes[u.randint(len(axes))] if len(axes) > 1 else axes[0]
        side = p[3 + a]
        k = 1 + u.randint(side - 1)
        q1, q2 = list(p), list(p)
        q1[3 + a] = k
        q2[a] += k
        q2[3 + a] = side - k
        done[i] = tuple(q1)
        done.append(tuple(q2))
    return np.array(done, dtype=np.int32)


def _support_matrix(pcs: np.ndarray) -> np.ndarray:
    """below[i, j] = piece j lies directly beneath piece i (top face touches
    bottom face with positive xy-overlap area)."""
    x, y, z, l, w, h = (pcs[:, k] for k in range(6))
    touch = (z + h)[None, :] == z[:, None]
    ox = np.minimum((x + l)[:, None], (x + l)[None, :]) - np.maximum(x[:, None], x[None, :])
    oy = np.minimum((y + w)[:, None], (y + w)[None, :]) - np.maximum(y[:, None], y[None, :])
    return touch & (ox > 0) & (oy > 0)


def _order_cut2(pcs: np.ndarray, u: _Uniforms) -> np.ndarray:
    """Random topological order: each step picks uniformly among pieces whose
    supporters have all been placed."""
    below = _support_matrix(pcs)
    need = below.sum(axis=1).tolist()
    above: list[list[int]] = [[] for _ in range(len(pcs))]
    for i, j in zip(*np.nonzero(below)):  # j supports i
        above[int(j)].append(int(i))
    avail = [i for i, c in enumerate(need) if c == 0]
    order = []
    while avail:
        k = u.randint(len(avail))
        i = avail[k]
        avail[k] = avail[-1]
        avail.pop()
        order.append(i)
        for j in above[i]:
            need[j] -= 1
            if need[j] == 0:
                avail.append(j)
    return np.array(order, dtype=np.int64)


def generate_cut(
    count: int,
    bin_size,
    seed: int | None,
    order: str = "cut1",
    item_set: str = "125",
    return_positions: bool = False,
    nonunit: bool = False,
    pieces: tuple[int, int] | None = None,
):
    """CUT-1 / CUT-2 sequences by cutting stock (section 4.2).

    The bin is cut into pieces of the item set (see :func:`_cut_pieces`), or,
    with ``pieces=(lo, hi)``, into lo..hi pieces by guillotine cuts of the
    largest piece (:func:`_guillotine_pieces`; the item set only gives the
    lattice); the pieces tile the bin exactly. ``order="cut1"``: by FLB z, bottom to top,
    ties in random order. ``order="cut2"``: random order respecting stacking
    dependency (a piece comes after every piece directly beneath it).
    With ``return_positions=True`` also returns each sequence's FLB positions in
    grid cells, (n_i, 3) — int32 for exact sets, float64 (true positions) for
    the non-unit set.
    """
    if order not in ("cut1", "cut2"):
        raise ValueError(f"unknown cut order {order!r} (expected 'cut1' or 'cut2')")
    name = "nonunit" if nonunit else item_set
    b = _check_bin(bin_size)
    spec = get_spec(name)
    units_to_grid(np.ones((1, 3), np.int32), name, b)  # fail fast on a bad bin
    sizes, poss = [], []
    for rng in _streams(seed, count):
        u = _Uniforms(rng)
        if pieces is None:
            pcs = _cut_pieces(u, spec.divisions, spec.lo, spec.hi)
        else:
            pcs = _guillotine_pieces(u, spec.divisions, pieces)
        if order == "cut1":
            perm = rng.permutation(len(pcs))
            idx = perm[np.argsort(pcs[perm, 2], kind="stable")]
        else:
            idx = _order_cut2(pcs, u)
        pcs = pcs[idx]
        sizes.append(pcs[:, 3:])
        poss.append(pcs[:, :3])
    ss = _finish(sizes, name, b, order, seed)
    if not return_positions:
        return ss
    scale = np.array(b, dtype=np.float64) / spec.divisions
    if spec.exact:
        pos = [(p * (np.array(b) // spec.divisions)).astype(np.int32) for p in poss]
    else:
        pos = [p * scale for p in poss]
    return ss, pos


def generate(
    kind: str,
    count: int,
    size,
    seed: int | None,
    nonunit: bool = False,
    item_set: str = "125",
) -> SequenceSet:
    """Dispatch to RS/CUT-1/CUT-2 and the transfer kinds (rs64: RS on the 64-type
    set; rs-skew: RS with :func:`rs_skew_weights`; guillotine: CUT-2 order of
    :data:`GUILLOTINE_PIECES` guillotine pieces). ``size`` is a resolution R
    (bin R x R x R) or a bin size (L, W, H). The transfer kinds fix their item
    set and take no ``nonunit``."""
    b = (int(size),) * 3 if np.isscalar(size) else tuple(size)
    if kind in TRANSFER_KINDS + ("mix",) and (nonunit or item_set != "125"):
        raise ValueError(f"data kind {kind!r} fixes its item set (no nonunit or item_set)")
    if kind == "mix":
        return generate_mix(count, b, seed)
    if kind == "rs":
        return generate_rs(count, b, seed, item_set=item_set, nonunit=nonunit)
    if kind in ("cut1", "cut2"):
        return generate_cut(count, b, seed, order=kind, item_set=item_set, nonunit=nonunit)
    if kind == "rs64":
        ss = generate_rs(count, b, seed, item_set="64")
    elif kind == "rs-skew":
        ss = generate_rs(count, b, seed, weights=rs_skew_weights("125"))
    elif kind == "guillotine":
        ss = generate_cut(count, b, seed, order="cut2", pieces=GUILLOTINE_PIECES)
    else:
        raise ValueError(f"unknown data kind {kind!r} (expected one of: "
                         f"{', '.join(GENERATED_KINDS)})")
    ss.kind = kind
    return ss


HELDOUT_SEED = 10_000


def heldout(kind: str, count: int, size, seed: int = 0, nonunit: bool = False) -> SequenceSet:
    """The held-out sequences that training runs pick their checkpoints on (``bpp3d train``,
    ``bpp3d train-after``, scripts/heldout.py): ``generate(kind, count, size,
    HELDOUT_SEED + seed)``, off the test sets' seeds and the training runs' own."""
    return generate(kind, count, size, HELDOUT_SEED + int(seed), nonunit=nonunit)


def generate_mix(count: int, size, seed: int | None) -> SequenceSet:
    """``count`` sequences, each of a kind of :data:`MIX_KINDS` drawn uniformly, and then
    generated, from the sequence's own stream (so sequence ``i`` does not depend on
    ``count``). ``size`` as for :func:`generate`."""
    b = (int(size),) * 3 if np.isscalar(size) else tuple(size)
    seqs = []
    for rng in _streams(seed, count):
        kind = MIX_KINDS[int(rng.integers(len(MIX_KINDS)))]
        seqs.append(generate(kind, 1, b, int(rng.integers(2**63 - 1))).sequences[0])
    if not seqs:
        generate_rs(0, b, seed)  # still validates the bin
    return SequenceSet(b, seqs, None, "mix", seed)


# --------------------------------------------------------------------------- IO


def _one_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return f"{type(e).__name__}: {s[0]}" if s else type(e).__name__


def _concat(seqset: SequenceSet) -> tuple[np.ndarray, np.ndarray]:
    lens = [len(s) for s in seqset.sequences]
    offsets = np.zeros(len(lens) + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    items = (
        np.concatenate([np.asarray(s, dtype=np.int32) for s in seqset.sequences])
        if lens
        else np.zeros((0, 3), np.int32)
    )
    return items, offsets


def _write_npz(seqset: SequenceSet, f) -> None:
    items, offsets = _concat(seqset)
    arrays = dict(
        items=items,
        offsets=offsets,
        bin_size=np.array(seqset.bin_size, dtype=np.int64),
        kind=np.array(str(seqset.kind)),
        seed=np.array([] if seqset.seed is None else [int(seqset.seed)], dtype=np.int64),
        format_version=np.array(1, dtype=np.int64),
    )
    if seqset.true_sizes is not None:
        arrays["true_sizes"] = np.concatenate(
            [np.asarray(t, dtype=np.float64) for t in seqset.true_sizes]
        )
    np.savez_compressed(f, **arrays)


def _write_json(seqset: SequenceSet, f) -> None:
    doc = {
        "bin": list(seqset.bin_size),
        "kind": seqset.kind,
        "seed": seqset.seed,
        "sequences": [np.asarray(s).astype(int).tolist() for s in seqset.sequences],
    }
    if seqset.true_sizes is not None:
        doc["true_sizes"] = [np.asarray(t, dtype=float).tolist() for t in seqset.true_sizes]
    f.write(json.dumps(doc, separators=(",", ":")).encode())


def _write_csv(seqset: SequenceSet, f) -> None:
    parts = ["l,w,h"]
    for i, s in enumerate(seqset.sequences):
        if i:
            parts.append("#")
        parts.extend(f"{int(a)},{int(b)},{int(c)}" for a, b, c in np.asarray(s).tolist())
    f.write(("\n".join(parts) + "\n").encode())


def _write_pt(seqset: SequenceSet, f, sentinel: bool) -> None:
    import torch

    data = []
    for s in seqset.sequences:
        seq = np.asarray(s).astype(int).tolist()
        if sentinel:
            seq.append(list(seqset.bin_size))
        data.append(seq)
    torch.save(data, f)


def save(seqset: SequenceSet, path) -> None:
    """Validate and write atomically; format from the suffix (.npz, .json, .csv, .pt).

    .csv keeps only sizes (rows ``l,w,h``, header, ``#`` between sequences).
    """
    path = Path(path)
    validate_items(seqset)
    ext = path.suffix.lower()
    writers = {
        ".npz": lambda f: _write_npz(seqset, f),
        ".json": lambda f: _write_json(seqset, f),
        ".csv": lambda f: _write_csv(seqset, f),
        ".pt": lambda f: _write_pt(seqset, f, sentinel=False),
    }
    if ext not in writers:
        raise DatasetError(f"unsupported dataset format {ext!r} for {path} (expected .npz, .json, .csv, .pt)")
    atomic_write(path, writers[ext])


def save_pt(seqset: SequenceSet, path, sentinel: bool = False) -> None:
    """Write the Online-3D-BPP-DRL benchmark format: a torch-saved list of
    sequences, each a list of [l, w, h]; ``sentinel=True`` appends the bin size
    [L, W, H] to every sequence (dropped again by :func:`load`)."""
    validate_items(seqset)
    atomic_write(Path(path), lambda f: _write_pt(seqset, f, sentinel))


def _as_items(obj, path, si) -> np.ndarray:
    try:
        a = np.asarray(obj)
        if a.dtype == object or not np.issubdtype(a.dtype, np.number):
            raise ValueError("non-numeric values")
    except (ValueError, TypeError) as e:
        raise DatasetError(f"cannot parse {path}: sequence {si}: {_one_line(e)}") from None
    if a.size == 0:
        return np.zeros((0, 3), np.int32)
    if a.ndim != 2 or a.shape[1] != 3:
        raise DatasetError(
            f"cannot parse {path}: sequence {si}: expected rows of 3 sizes, got shape {a.shape}"
        )
    return a


def _int_seqs(seqset: SequenceSet) -> SequenceSet:
    """Validate then cast sequences to int32."""
    validate_items(seqset)
    seqset.sequences = [np.ascontiguousarray(s, dtype=np.int32) for s in seqset.sequences]
    if seqset.true_sizes is not None:
        seqset.true_sizes = [np.asarray(t, dtype=np.float64) for t in seqset.true_sizes]
    return seqset


def _load_npz(path: Path, bin_size) -> SequenceSet:
    if not zipfile.is_zipfile(path):
        raise DatasetError(f"cannot parse {path}: not an .npz (zip) archive")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # BadZipFile, ValueError, OSError, EOFError ...
        raise DatasetError(f"cannot parse {path}: {_one_line(e)}") from None
    for key in ("items", "offsets", "bin_size"):
        if key not in d:
            raise DatasetError(f"cannot parse {path}: missing array {key!r}")
    items, off = d["items"], d["offsets"].astype(np.int64)
    if items.ndim != 2 or items.shape[1] != 3:
        raise DatasetError(f"cannot parse {path}: items must be (n, 3), got {items.shape}")
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or off[-1] != len(items) or np.any(np.diff(off) < 0):
        raise DatasetError(f"cannot parse {path}: offsets do not index the items array")
    if len(off) == 1:
        raise DatasetError(f"empty dataset file {path}")
    b = tuple(int(v) for v in d["bin_size"].tolist())
    if bin_size is not None and tuple(bin_size) != b:
        raise DatasetError(f"{path}: file bin size {b} differs from requested {tuple(bin_size)}")
    seqs = np.split(items, off[1:-1])
    trues = None
    if "true_sizes" in d:
        t = d["true_sizes"]
        if t.shape != items.shape:
            raise DatasetError(f"cannot parse {path}: true_sizes shape {t.shape} != items {items.shape}")
        trues = np.split(t.astype(np.float64), off[1:-1])
    kind = str(d["kind"]) if "kind" in d else "external"
    seed = int(d["seed"][0]) if "seed" in d and d["seed"].size else None
    return SequenceSet(b, seqs, trues, kind, seed)


def _load_json(path: Path, bin_size) -> SequenceSet:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot parse {path}: {_one_line(e)}") from None
    if not text.strip():
        raise DatasetError(f"empty dataset file {path}")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"cannot parse {path}: {_one_line(e)}") from None
    if isinstance(doc, list):  # bare list of sequences
        doc = {"sequences": doc}
    if not isinstance(doc, dict) or not isinstance(doc.get("sequences"), list):
        raise DatasetError(f"cannot parse {path}: expected an object with a 'sequences' list")
    if not doc["sequences"]:
        raise DatasetError(f"empty dataset file {path}")
    b = doc.get("bin", bin_size if bin_size is not None else (10, 10, 10))
    if bin_size is not None and "bin" in doc and tuple(bin_size) != tuple(doc["bin"]):
        raise DatasetError(f"{path}: file bin size {tuple(doc['bin'])} differs from requested {tuple(bin_size)}")
    b = _check_bin(b, lambda m: DatasetError(f"{path}: {m}"))
    seqs = [_as_items(s, path, i) for i, s in enumerate(doc["sequences"])]
    trues = None
    if doc.get("true_sizes") is not None:
        if not isinstance(doc["true_sizes"], list):
            raise DatasetError(f"cannot parse {path}: 'true_sizes' must be a list")
        trues = [_as_items(t, path, i).astype(np.float64) for i, t in enumerate(doc["true_sizes"])]
    seed = doc.get("seed")
    if seed is not None and not isinstance(seed, int):
        raise DatasetError(f"cannot parse {path}: 'seed' must be an integer or null")
    return SequenceSet(b, seqs, trues, str(doc.get("kind", "external")), seed)


def _load_csv(path: Path, bin_size) -> SequenceSet:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot parse {path}: {_one_line(e)}") from None
    seqs: list[list[tuple[int, int, int]]] = [[]]
    seen_row = False
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            if seqs[-1]:
                seqs.append([])
            continue
        fields = [s.strip() for s in line.split(",")]
        try:
            vals = [float(s) for s in fields]
        except ValueError:
            if not seen_row:  # header line, e.g. "l,w,h"
                seen_row = True
                continue
            raise DatasetError(f"cannot parse {path}: line {ln}: expected 3 numbers, got {line!r}") from None
        seen_row = True
        if len(vals) != 3:
            raise DatasetError(f"cannot parse {path}: line {ln}: expected 3 numbers, got {len(vals)}")
        if not all(np.isfinite(v) and v == int(v) for v in vals):
            raise DatasetError(f"cannot parse {path}: line {ln}: sizes must be integers, got {line!r}")
        seqs[-1].append(tuple(int(v) for v in vals))
    seqs = [s for s in seqs if s]
    if not seqs:
        raise DatasetError(f"empty dataset file {path}")
    b = _check_bin(bin_size if bin_size is not None else (10, 10, 10), lambda m: DatasetError(f"{path}: {m}"))
    return SequenceSet(b, [np.array(s, dtype=np.int64) for s in seqs], None, "external", None)


def _load_pt(path: Path, bin_size) -> SequenceSet:
    import torch

    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # UnpicklingError, RuntimeError, EOFError ...
        msg = _one_line(e).split(". ")[0]  # torch's hints about weights_only do not apply
        raise DatasetError(
            f"cannot parse {path}: not a torch-saved list of [l, w, h] sequences ({msg})"
        ) from None
    if isinstance(data, torch.Tensor):
        data = data.tolist()
    if isinstance(data, tuple):
        data = list(data)
    if not isinstance(data, list):
        raise DatasetError(f"cannot parse {path}: expected a list of sequences, got {type(data).__name__}")
    if not data:
        raise DatasetError(f"empty dataset file {path}")
    b = _check_bin(bin_size if bin_size is not None else (10, 10, 10), lambda m: DatasetError(f"{path}: {m}"))
    seqs = []
    for i, s in enumerate(data):
        if isinstance(s, torch.Tensor):
            s = s.tolist()
        a = _as_items(s, path, i)
        if len(a) and tuple(a[-1].tolist()) == b:  # trailing bin-size sentinel
            a = a[:-1]
        seqs.append(a)
    return SequenceSet(b, seqs, None, "external", None)


_LOADERS = {".npz": _load_npz, ".json": _load_json, ".csv": _load_csv, ".pt": _load_pt}


def load(path, bin_size=None) -> SequenceSet:
    """Read and validate a data set (.npz, .json, .csv or .pt).

    .npz/.json carry their bin size (``bin_size``, if given, must match);
    .csv/.pt use ``bin_size`` or (10, 10, 10). For .pt (Online-3D-BPP-DRL
    benchmark) a trailing [L, W, H] equal to the bin size is dropped.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _LOADERS:
        raise DatasetError(f"unsupported dataset format {ext!r} for {path} (expected .npz, .json, .csv, .pt)")
    if not path.is_file():
        raise DatasetError(f"dataset file {path} does not exist")
    if path.stat().st_size == 0:
        raise DatasetError(f"empty dataset file {path}")
    ss = _LOADERS[ext](path, bin_size)
    try:
        return _int_seqs(ss)
    except DatasetError as e:
        raise DatasetError(f"{path}: {e}") from None


# --------------------------------------------------------------------------- test sets


def cache_dir() -> Path:
    """``$BPP3D_CACHE``, else ``$XDG_CACHE_HOME/bpp3d``, else ``~/.cache/bpp3d``."""
    if os.environ.get("BPP3D_CACHE"):
        return Path(os.environ["BPP3D_CACHE"]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "bpp3d"


def _test_set_params(kind: str, resolution: int, nonunit: bool) -> tuple[int, str]:
    if kind not in TEST_SET_SEEDS:
        raise ValueError(f"unknown data kind {kind!r} (expected one of: {', '.join(ALL_KINDS)})")
    if nonunit and kind in TRANSFER_KINDS:
        raise ValueError(f"data kind {kind!r} has no non-unit test set")
    seed = TEST_SET_SEEDS[kind] + (NONUNIT_SEED_OFFSET if nonunit else 0)
    tag = "_nonunit" if nonunit else ""
    return seed, f"test_{kind}{tag}_r{int(resolution)}_s{seed}_v{GENERATOR_VERSION}.npz"


def _matches(ss: SequenceSet, kind: str, b, seed: int, count: int) -> bool:
    return ss.kind == kind and ss.bin_size == b and ss.seed == seed and len(ss) == count


def test_set(kind: str, resolution: int, nonunit: bool = False) -> SequenceSet:
    """The fixed 2000-sequence test set (section 4.2) for ``kind`` at bin R^3.

    Seeds: rs 2026, cut1 2027, cut2 2028 (+100 for non-unit items), the same
    at every resolution; the transfer kinds rs64 2029, rs-skew 2030,
    guillotine 2031 (never shipped: generated and cached). Looked up in the package's ``data/`` folder, then the
    cache (:func:`cache_dir`), else generated (bit-identically) and cached.
    """
    seed, fname = _test_set_params(kind, resolution, nonunit)
    b = (int(resolution),) * 3
    candidates = []
    try:
        from importlib.resources import files

        candidates.append(Path(str(files("bpp3d") / "data" / fname)))
    except (ModuleNotFoundError, TypeError):
        pass
    cpath = cache_dir() / fname
    candidates.append(cpath)
    for p in candidates:
        if p.is_file():
            try:
                ss = load(p)
            except DatasetError:
                continue
            if _matches(ss, kind, b, seed, TEST_SET_COUNT):
                return ss
    ss = generate(kind, TEST_SET_COUNT, b, seed, nonunit=nonunit)
    try:
        cpath.parent.mkdir(parents=True, exist_ok=True)
        save(ss, cpath)
    except OSError:
        pass  # read-only cache: still return the generated set
    return ss


test_set.__test__ = False  # not a pytest test despite the name


def build_shipped_test_sets(directory, resolutions=(10, 100), nonunit: bool = False) -> list[Path]:
    """Write the test sets as .npz files into ``directory`` (e.g. ``src/bpp3d/data``)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for res in resolutions:
        for kind in KINDS:
            seed, fname = _test_set_params(kind, res, nonunit)
            ss = generate(kind, TEST_SET_COUNT, (res,) * 3, seed, nonunit=nonunit)
            save(ss, d / fname)
            out.append(d / fname)
    return out
