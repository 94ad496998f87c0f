"""numba kernels that build sparse-convolution rule books (see conv.py for how they are used).

A rule book lists, for every kernel offset k (flattened ``(kd * kH + kh) * kW + kw``, the order of
the weight's ``(kD, kH, kW)`` axes), the int64 pairs ``(in_idx, out_idx)`` such that input row
``in_idx`` contributes ``W_k @ x[in_idx]`` to output row ``out_idx``. Pairs are grouped by offset
(``counts[k]`` of them for offset k, in increasing k).

Active sites are found with the open-addressing hash table of ``ops.hash_table``. A
site's key is ``((b * D + z) * H + y) * W + x`` (the caller checks that it fits in ``KEY_BITS``);
the table holds blocks of 16 consecutive keys (see ``BLOCK_BITS``), so memory is O(number of
sites), never O(grid).

The kernels are single-threaded on purpose: numba's OpenMP layer and torch's bundled OpenMP
runtime are two thread pools that spin against each other on the same cores (measured here: with
torch imported, ``prange`` versions of these kernels ran 1.2-8x slower than single-threaded, and
torch's GEMMs after them slowed down too), and torch's GEMM/gather already use the cores. All
kernels take int32 indices and int64 geometry vectors, so each compiles once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from numba import njit

from ..hash_table import VALUE_BITS, lookup, lookup_or_insert, new_table, prefetch_key

# Sites are grouped in blocks of BLOCK consecutive keys (x-runs of one grid row): the hash table
# maps a block key ``key >> BLOCK_BITS`` to a block, whose BLOCK rows live in one 64-byte line.
# The 3 x-neighbours in a kernel row then cost one probe, not three: a 3x3x3 SubM site costs
# ~5 probes (13 offsets before the centre, 5 kernel rows) instead of 13 (measured 2x faster).
BLOCK_BITS = 4
BLOCK = 1 << BLOCK_BITS
BLOCK_MASK = BLOCK - 1
# Block numbers are the table's values
MAX_BLOCKS = 1 << VALUE_BITS
# How many sites ahead a hash probe is prefetched (as in the voxelization kernels).
PREFETCH_AHEAD = 16


@njit(cache=True)
def site_keys(indices, shape):
    """(N,) int64 key ``((b * D + z) * H + y) * W + x`` of each row of indices (N, 4) int32."""
    n = indices.shape[0]
    d, h, w = shape[0], shape[1], shape[2]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        b, z, y, x = indices[i, 0], indices[i, 1], indices[i, 2], indices[i, 3]
        keys[i] = ((np.int64(b) * d + z) * h + y) * w + x
    return keys


@njit(cache=True)
def _block_of(table, blocks, bkey, num_blocks):
    """Block of block key bkey; a new one (all -1) if absent. Returns (block, num_blocks)."""
    blk = lookup_or_insert(table, bkey, num_blocks)
    if blk == num_blocks:
        for s in range(BLOCK):
            blocks[blk, s] = -1
        num_blocks += 1
    return blk, num_blocks


@njit(cache=True)
def build_site_blocks(keys):
    """Blocked hash of the sites keys (N,) int64: table (block key -> block), blocks (., BLOCK)
    int32 rows (-1 empty), and the first row that repeats an earlier site, or -1."""
    n = keys.shape[0]
    table = new_table(n)
    blocks = np.empty((max(n, 1), BLOCK), dtype=np.int32)
    num_blocks = 0
    for i in range(n):
        if i + PREFETCH_AHEAD < n:
            prefetch_key(table, keys[i + PREFETCH_AHEAD] >> BLOCK_BITS)
        blk, num_blocks = _block_of(table, blocks, keys[i] >> BLOCK_BITS, num_blocks)
        slot = keys[i] & BLOCK_MASK
        if blocks[blk, slot] >= 0:
            return table, blocks, i
        blocks[blk, slot] = i
    return table, blocks, -1


@njit(cache=True)
def _subm_geometry(ksize):
    """Centre offset of a SubM kernel and whether it is point-symmetric (all sizes odd)."""
    centre = (((ksize[0] - 1) // 2) * ksize[1] + (ksize[1] - 1) // 2) * ksize[2] + (
        ksize[2] - 1
    ) // 2
    mirror = (ksize[0] % 2 == 1) and (ksize[1] % 2 == 1) and (ksize[2] % 2 == 1)
    return centre, mirror


@njit(cache=True)
def subm_neighbors(indices, keys, table, blocks, shape, ksize, dilation):
    """(K, N) int32: row of the active site at ``o + (k - (K - 1) // 2) * dilation``, else -1,
    and (K,) int64 the number of such sites per offset.

    Column o is output site o (= input site o). Only the probed offsets' rows are filled: not
    the centre (the identity, applied without a rule book), and with odd kernel sizes only the
    offsets before the centre: the kernel is point-symmetric, so a hit ``o + off_k = j`` is also
    the pair ``j + off_{K-1-k} = o`` (subm_pairs writes both). Kernel rows (kd, kh) are the
    outer loop so that one site's probes of a row fall into the same block.
    """
    n = indices.shape[0]
    kvol = ksize[0] * ksize[1] * ksize[2]
    d, h, w = shape[0], shape[1], shape[2]
    cd, ch, cw = (ksize[0] - 1) // 2, (ksize[1] - 1) // 2, (ksize[2] - 1) // 2
    centre, mirror = _subm_geometry(ksize)
    nbr = np.empty((kvol, n), dtype=np.int32)
    counts = np.zeros(kvol, dtype=np.int64)
    for kd in range(ksize[0]):
        dz = (kd - cd) * dilation[0]
        for kh in range(ksize[1]):
            dy = (kh - ch) * dilation[1]
            k0 = (kd * ksize[1] + kh) * ksize[2]
            if mirror and k0 > centre:
                continue
            for kw in range(ksize[2]):
                nbr[k0 + kw, :] = -1
            row_key = (dz * h + dy) * w
            for i in range(n):
                if i + PREFETCH_AHEAD < n:
                    prefetch_key(table, (keys[i + PREFETCH_AHEAD] + row_key) >> BLOCK_BITS)
                z = indices[i, 1] + dz
                y = indices[i, 2] + dy
                if z < 0 or z >= d or y < 0 or y >= h:
                    continue
                last_bkey = np.int64(-1)
                blk = np.int64(-1)
                for kw in range(ksize[2]):
                    k = k0 + kw
                    if k == centre or (mirror and k > centre):
                        continue
                    dx = (kw - cw) * dilation[2]
                    x = indices[i, 3] + dx
                    if x < 0 or x >= w:
                        continue
                    key = keys[i] + row_key + dx
                    bkey = key >> BLOCK_BITS
                    if bkey != last_bkey:
                        blk = lookup(table, bkey)
                        last_bkey = bkey
                    if blk < 0:
                        continue
                    j = blocks[blk, key & BLOCK_MASK]
                    if j >= 0:
                        nbr[k, i] = j
                        counts[k] += 1
    return nbr, counts


@njit(cache=True)
def subm_pairs(nbr, counts, ksize):
    """SubM pairs from subm_neighbors' table: out_rows, in_rows (P,) int64 grouped by offset.

    Within a probed offset the pairs come in increasing output row; a mirrored offset
    K - 1 - k holds offset k's pairs swapped (in increasing input row).
    """
    kvol, n = nbr.shape
    centre, mirror = _subm_geometry(ksize)
    counts = counts.copy()
    if mirror:
        for k in range(centre):
            counts[kvol - 1 - k] = counts[k]
    starts = np.zeros(kvol + 1, dtype=np.int64)
    for k in range(kvol):
        starts[k + 1] = starts[k] + counts[k]
    total = starts[kvol]
    # one spare slot: the branch-free loop writes every entry and advances past the valid ones
    # (a data-dependent branch per entry mispredicts on sparse data); a group's spare write
    # lands on the next group's first slot, which is written afterwards
    out_rows = np.empty(total + 1, dtype=np.int64)
    in_rows = np.empty(total + 1, dtype=np.int64)
    for k in range(kvol):
        if k == centre or (mirror and k > centre):
            continue
        p = starts[k]
        for i in range(n):
            j = nbr[k, i]
            out_rows[p] = i
            in_rows[p] = j
            p += j >= 0
    if mirror:
        for k in range(centre):
            a = starts[k]
            b = starts[kvol - 1 - k]
            for t in range(counts[k]):
                out_rows[b + t] = in_rows[a + t]
                in_rows[b + t] = out_rows[a + t]
    return out_rows[:total], in_rows[:total], counts


@njit(cache=True)
def _axis_rules(size, out_size, k, s, p, dil):
    """Per input coordinate c in [0, size): its (kernel index, output coordinate) pairs.

    Output o gets input c through kernel index kk when ``o * s - p + kk * dil == c``.
    """
    cnt = np.zeros(size, dtype=np.int64)
    kk_of = np.empty((size, k), dtype=np.int64)
    o_of = np.empty((size, k), dtype=np.int64)
    for c in range(size):
        for kk in range(k):
            t = c + p - kk * dil
            if t >= 0 and t % s == 0 and t // s < out_size:
                kk_of[c, cnt[c]] = kk
                o_of[c, cnt[c]] = t // s
                cnt[c] += 1
    return cnt, kk_of, o_of


@njit(cache=True)
def conv_num_pairs(indices, in_shape, out_shape, ksize, stride, padding, dilation):
    """Number of (input, offset) pairs of a strided sparse conv over indices (N, 4) int32."""
    cz = _axis_rules(in_shape[0], out_shape[0], ksize[0], stride[0], padding[0], dilation[0])[0]
    cy = _axis_rules(in_shape[1], out_shape[1], ksize[1], stride[1], padding[1], dilation[1])[0]
    cx = _axis_rules(in_shape[2], out_shape[2], ksize[2], stride[2], padding[2], dilation[2])[0]
    num_pairs = 0
    for i in range(indices.shape[0]):
        num_pairs += cz[indices[i, 1]] * cy[indices[i, 2]] * cx[indices[i, 3]]
    return num_pairs


@njit(cache=True)
def conv_candidates(indices, in_shape, out_shape, ksize, stride, padding, dilation, num_pairs):
    """Output sites of a strided sparse conv, numbered in order of first appearance.

    indices (N, 4) int32 must lie inside in_shape (the caller checks). Returns the pairs as
    (offset, input row, output number) int32 arrays (P,), the pairs per offset (K,) int64, the
    output sites (M, 4) int32 [b, z, y, x] and their blocked hash (table, blocks, block keys),
    which ``conv_pairs`` uses to renumber the outputs in key order. The caller checks with
    conv_num_pairs that the block numbers fit the table's values.
    """
    n = indices.shape[0]
    od, oh, ow = out_shape[0], out_shape[1], out_shape[2]
    cz, kz, oz = _axis_rules(in_shape[0], od, ksize[0], stride[0], padding[0], dilation[0])
    cy, ky, oy = _axis_rules(in_shape[1], oh, ksize[1], stride[1], padding[1], dilation[1])
    cx, kx, ox = _axis_rules(in_shape[2], ow, ksize[2], stride[2], padding[2], dilation[2])
    # num_pairs (conv_num_pairs) bounds the number of outputs for the table
    table = new_table(num_pairs)
    blocks = np.empty((max(num_pairs, 1), BLOCK), dtype=np.int32)
    block_keys = np.empty(max(num_pairs, 1), dtype=np.int64)
    out_coords = np.empty((num_pairs, 4), dtype=np.int32)
    # int32: offsets, rows and outputs are < 2**26 (checked by the caller)
    pair_k = np.empty(num_pairs, dtype=np.int32)
    pair_in = np.empty(num_pairs, dtype=np.int32)
    pair_out = np.empty(num_pairs, dtype=np.int32)
    counts = np.zeros(ksize[0] * ksize[1] * ksize[2], dtype=np.int64)
    num_blocks = 0
    m = 0
    p = 0
    last_bkey = np.int64(-1)
    blk = np.int64(-1)
    for i in range(n):
        b = np.int64(indices[i, 0])
        z, y, x = indices[i, 1], indices[i, 2], indices[i, 3]
        for a in range(cz[z]):
            kbase_z = kz[z, a] * ksize[1]
            key_z = b * od + oz[z, a]
            for bb in range(cy[y]):
                kbase_y = (kbase_z + ky[y, bb]) * ksize[2]
                key_y = (key_z * oh + oy[y, bb]) * ow
                for cc in range(cx[x]):
                    key = key_y + ox[x, cc]
                    bkey = key >> BLOCK_BITS
                    if bkey != last_bkey:
                        nb_before = num_blocks
                        blk, num_blocks = _block_of(table, blocks, bkey, num_blocks)
                        if num_blocks != nb_before:
                            block_keys[blk] = bkey
                        last_bkey = bkey
                    slot = key & BLOCK_MASK
                    row = blocks[blk, slot]
                    if row < 0:
                        row = m
                        blocks[blk, slot] = m
                        out_coords[m, 0] = b
                        out_coords[m, 1] = oz[z, a]
                        out_coords[m, 2] = oy[y, bb]
                        out_coords[m, 3] = ox[x, cc]
                        m += 1
                    k = kbase_y + kx[x, cc]
                    pair_k[p] = k
                    counts[k] += 1
                    pair_in[p] = i
                    pair_out[p] = row
                    p += 1
    return pair_k, pair_in, pair_out, counts, out_coords[:m], table, blocks, block_keys[:num_blocks]


@njit(cache=True)
def conv_pairs(sorted_block_keys, table, blocks, pair_k, pair_in, pair_out, counts, out_coords):
    """Renumbers conv_candidates' outputs in key order and groups its pairs by offset.

    sorted_block_keys (B,) int64 are the block keys in increasing order (numpy's sort is several
    times faster than numba's); walking their blocks visits the outputs in key order. Returns
    out_indices (M, 4) int32 [b, z, y, x] sorted by (b, z, y, x), and in_rows, out_rows (P,)
    int64 grouped by offset (a counting sort), in input order within an offset.
    """
    m = out_coords.shape[0]
    rank = np.empty(m, dtype=np.int64)
    out_indices = np.empty((m, 4), dtype=np.int32)
    r = 0
    for t in range(sorted_block_keys.shape[0]):
        blk = lookup(table, sorted_block_keys[t])
        for s in range(BLOCK):
            row = blocks[blk, s]
            if row >= 0:
                rank[row] = r
                for c in range(4):
                    out_indices[r, c] = out_coords[row, c]
                r += 1
    kvol = counts.shape[0]
    fill = np.zeros(kvol, dtype=np.int64)
    for k in range(1, kvol):
        fill[k] = fill[k - 1] + counts[k - 1]
    num_pairs = pair_k.shape[0]
    in_rows = np.empty(num_pairs, dtype=np.int64)
    out_rows = np.empty(num_pairs, dtype=np.int64)
    for p in range(num_pairs):
        q = fill[pair_k[p]]
        fill[pair_k[p]] = q + 1
        in_rows[q] = pair_in[p]
        out_rows[q] = rank[pair_out[p]]
    return out_indices, in_rows, out_rows


@njit(cache=True)
def scatter_add_rows(out, index, src):
    """out[index[p]] += src[p] for out (M, C), index (P,) int64, src (P, C) (float32 or float64).

    Sequential, so the sums are deterministic; about twice as fast as torch's CPU index_add_.
    """
    c = out.shape[1]
    for p in range(index.shape[0]):
        o = index[p]
        for j in range(c):
            out[o, j] += src[p, j]


# --------------------------------------------------------------------------- Python side

Triple = Tuple[int, int, int]


@dataclass
class RuleBook:
    """Pairs of one convolution geometry, as stored in ``SparseConvTensor.indice_dict``.

    ``in_idx`` / ``out_idx`` (P,) int64 rows of the conv's input / output sites; ``groups`` lists
    ``(k, start, end)`` for the offsets that have pairs (``pairs[start:end]`` use weight offset
    k). ``centre`` is the SubM identity offset (applied to all sites, not listed in the pairs).
    ``in_indices`` / ``out_indices`` (int32, CPU or the features' device) are the sites an
    inverse convolution needs.
    """

    subm: bool
    kernel_size: Triple
    stride: Triple
    padding: Triple
    dilation: Triple
    in_shape: List[int]
    out_shape: List[int]
    in_indices: torch.Tensor
    out_indices: torch.Tensor
    in_idx: torch.Tensor
    out_idx: torch.Tensor
    groups: List[Tuple[int, int, int]]
    centre: Optional[int]
    _on_device: Dict[torch.device, Tuple[torch.Tensor, torch.Tensor]] = field(
        default_factory=dict, repr=False
    )

    @property
    def num_in(self) -> int:
        return int(self.in_indices.shape[0])

    @property
    def num_out(self) -> int:
        return int(self.out_indices.shape[0])

    @property
    def num_pairs(self) -> int:
        return int(self.in_idx.shape[0])

    def pairs_on(self, device: torch.device) -> Tuple[torch.Tensor, torch.Tensor]:
        """(in_idx, out_idx) on `device`, moved once and kept."""
        if device == self.in_idx.device:
            return self.in_idx, self.out_idx
        if device not in self._on_device:
            self._on_device[device] = (self.in_idx.to(device), self.out_idx.to(device))
        return self._on_device[device]


def _groups(counts: np.ndarray) -> List[Tuple[int, int, int]]:
    starts = np.concatenate([[0], np.cumsum(counts)]).tolist()
    return [(k, starts[k], starts[k + 1]) for k in range(len(counts)) if counts[k] > 0]


def _vec(values: Triple) -> np.ndarray:
    return np.asarray(values, dtype=np.int64)


def _indices_numpy(indices: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(indices.detach().cpu().numpy())


def build_subm_rulebook(
    indices: torch.Tensor, spatial_shape: List[int], kernel_size: Triple, dilation: Triple
) -> RuleBook:
    """Rule book of a submanifold conv over sites indices (N, 4) int32 (already validated)."""
    idx = _indices_numpy(indices)
    shape = _vec(spatial_shape)
    keys = site_keys(idx, shape)
    table, blocks, dup = build_site_blocks(keys)
    if dup >= 0:
        first = int(np.nonzero(keys == keys[dup])[0][0])
        raise ValueError(
            f"indices: row {dup} repeats the site of row {first} ({idx[dup].tolist()}); "
            "sites must be unique"
        )
    ksize = _vec(kernel_size)
    nbr, counts = subm_neighbors(idx, keys, table, blocks, shape, ksize, _vec(dilation))
    out_rows, in_rows, counts = subm_pairs(nbr, counts, ksize)
    kd, kh, kw = kernel_size
    centre = (((kd - 1) // 2) * kh + (kh - 1) // 2) * kw + (kw - 1) // 2
    return RuleBook(
        subm=True,
        kernel_size=tuple(kernel_size),
        stride=(1, 1, 1),
        padding=tuple((k - 1) // 2 * d for k, d in zip(kernel_size, dilation)),
        dilation=tuple(dilation),
        in_shape=list(spatial_shape),
        out_shape=list(spatial_shape),
        in_indices=indices,
        out_indices=indices,
        in_idx=torch.from_numpy(in_rows),
        out_idx=torch.from_numpy(out_rows),
        groups=_groups(counts),
        centre=centre,
    )


def conv_output_shape(
    spatial_shape: List[int], kernel_size: Triple, stride: Triple, padding: Triple, dilation: Triple
) -> List[int]:
    """``floor((D + 2p - d (k - 1) - 1) / s) + 1`` per axis (as torch's conv3d)."""
    return [
        (n + 2 * p - d * (k - 1) - 1) // s + 1
        for n, k, s, p, d in zip(spatial_shape, kernel_size, stride, padding, dilation)
    ]


def build_conv_rulebook(
    indices: torch.Tensor,
    spatial_shape: List[int],
    kernel_size: Triple,
    stride: Triple,
    padding: Triple,
    dilation: Triple,
) -> RuleBook:
    """Rule book and output sites of a regular sparse conv over indices (N, 4) int32."""
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding, dilation)
    if min(out_shape) < 1:
        raise ValueError(
            f"spatial_shape: {spatial_shape} is too small for kernel_size {kernel_size}, "
            f"stride {stride}, padding {padding}, dilation {dilation} (output {out_shape})"
        )
    idx = _indices_numpy(indices)
    geometry = [_vec(v) for v in (spatial_shape, out_shape, kernel_size, stride, padding, dilation)]
    num_pairs = conv_num_pairs(idx, *geometry)
    if num_pairs >= MAX_BLOCKS:  # bounds the output blocks, numbered by the table's values
        raise ValueError(
            f"indices: {idx.shape[0]} sites give {num_pairs} (site, offset) pairs; at most "
            f"{MAX_BLOCKS - 1} are supported"
        )
    pair_k, pair_in, pair_out, counts, out_coords, table, blocks, block_keys = conv_candidates(
        idx, *geometry, num_pairs
    )
    out_sites, in_rows, out_rows = conv_pairs(
        np.sort(block_keys), table, blocks, pair_k, pair_in, pair_out, counts, out_coords
    )
    return RuleBook(
        subm=False,
        kernel_size=tuple(kernel_size),
        stride=tuple(stride),
        padding=tuple(padding),
        dilation=tuple(dilation),
        in_shape=list(spatial_shape),
        out_shape=out_shape,
        in_indices=indices,
        out_indices=torch.from_numpy(out_sites).to(indices.device),
        in_idx=torch.from_numpy(in_rows),
        out_idx=torch.from_numpy(out_rows),
        groups=_groups(counts),
        centre=None,
    )
