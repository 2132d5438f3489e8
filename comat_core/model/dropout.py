"""Dropout whose masks cost little on a CPU, and attention with dropout on its probabilities.

``nn.Dropout`` draws its CPU masks one element at a time (``bernoulli_``: a 32-bit Mersenne Twister draw and a
float compare per element, on one thread), and ``F.scaled_dot_product_attention(..., dropout_p=p)`` leaves the
fused flash kernel for the math path, which materialises, masks and differentiates whole (N, H, T, T) tensors.
Here:

- The masks (:func:`keep_mask`) take one byte of torch's generator per element (eight per full-range int64
  ``random_`` draw) and compare it with the top byte of the threshold ``t = round(p * 2**32)``; only the 1 in 256
  elements whose byte ties with it draw 24 more bits. An element is dropped exactly when the 32-bit number (its
  byte, then those 24 bits) is below ``t``: with probability ``t / 2**32``, p quantized to the nearest multiple of
  2^-32 (|error| <= 2^-33; for p = 0.1, 0.1000000000931), independently of every other element, given uniform
  generator bits. That is the mask of a 32-bit uniform integer compared with ``t``, at an eighth of the
  generator's work. All of a call's bytes are drawn in one call in the calling thread, then the ties' bits, so
  the mask depends only on the generator's state: ``torch.manual_seed`` makes a run reproducible, on any number
  of threads.
- :class:`Dropout` (in place of ``nn.Dropout``) applies a mask in a ``torch.autograd.Function`` that saves only
  the boolean keep mask: the output is ``x * keep * (1 / (1 - p))`` and the gradient ``grad * keep * (1 / (1 -
  p))``, computed as ``nn.Dropout`` computes them (kept values are ``x * scale`` in x's dtype, bit for bit).
  Identity in eval mode and at p = 0. ``inplace=True`` writes into its input, as ``nn.Dropout``'s does.
- :func:`attention` is softmax attention with such a mask on the probabilities, computed explicitly in blocks
  of rows small enough to stay in cache, each in tiles of queries that read only the keys their queries may
  attend (under a causal mask the first half of the queries skips most of the second half of the keys):
  scores, the boolean mask (True: may attend, SDPA's ``attn_mask`` rules, applied as SDPA's math path applies
  it, as a -inf bias; a row with no allowed key gives 0, as SDPA gives), softmax, the mask, the product with the
  values. Backward recomputes each tile's probabilities instead of keeping them, so a call holds q, k, v, the
  output and the boolean keep mask, where SDPA's math path holds (N, H, T, S) scores, probabilities and an fp32
  dropout mask.

The elementwise mask work runs through numpy on views of the tensors' memory (torch's CPU kernels for bool
masks are several times slower here), chunk by chunk so that it stays in cache, and with more than one torch
thread the chunks and blocks are shared out between threads, each running torch single-threaded. Off the CPU
both fall back to torch's own (``F.dropout``, SDPA's dropout); so does ``use_implementation("torch")``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

_FULL = 1 << 32
_LOW_BITS = 24
_LOW = 1 << _LOW_BITS
BLOCK_BYTES = 1 << 21
"""Target size of one block of :func:`attention`'s fp32 work, its (rows, H, T, S) scores (2 MiB)."""
QUERY_TILES = 2
"""Tiles of consecutive queries a block of :func:`attention` is computed in (each reads only the keys it needs)."""
_CHUNK = 1 << 19
"""Elements of :func:`dropout`'s and :func:`keep_mask`'s work at a time (2 MiB of fp32)."""
_NUMPY_DTYPES = (torch.float32, torch.float64)
IMPLEMENTATIONS = ("fast", "torch")
_implementation = "fast"


def implementation() -> str:
    """Which dropout the model's layers use: ``"fast"`` (this module's, the default) or ``"torch"`` (``F.dropout``
    and SDPA's own dropout, for comparison)."""
    return _implementation


@contextlib.contextmanager
def use_implementation(name: str) -> Iterator[None]:
    """Within the block, dropout (and attention with dropout) runs as implementation ``name``."""
    global _implementation
    if name not in IMPLEMENTATIONS:
        raise ValueError(f"dropout implementation must be one of {IMPLEMENTATIONS}, got {name!r}")
    before, _implementation = _implementation, name
    try:
        yield
    finally:
        _implementation = before


def drop_threshold(p: float) -> int:
    """The integer t with P(drop) = t / 2^32 exactly: ``round(p * 2**32)``."""
    return min(_FULL, max(0, round(p * _FULL)))


def drop_probability(p: float) -> float:
    """The drop probability :func:`keep_mask` realises for ``p`` (p quantized to a multiple of 2^-32)."""
    return drop_threshold(p) / _FULL


class _MaskDraw:
    """A keep mask of ``n`` elements from torch's generator, in three steps: :meth:`__init__` draws one byte per
    element in the calling thread (one full-range int64 ``random_`` call, 8 bytes a draw, into the mask's own
    memory); :meth:`compare` turns a range of bytes into keep flags in place (any thread, any order) and returns
    the range's ties; :meth:`resolve` draws 24 more bits for every tie, in order, in the calling thread. The
    generator's stream is consumed in one order whatever the threads do, so the mask depends only on its state."""

    def __init__(self, n: int, p: float, generator: torch.Generator | None) -> None:
        self.n, self.t, self.generator = n, drop_threshold(p), generator
        self.high, self.low = self.t >> _LOW_BITS, self.t & (_LOW - 1)  # keep iff (byte, 24 bits) >= (high, low)
        self.words = torch.empty((n + 7) // 8, dtype=torch.int64)
        if 0 < self.t < _FULL:
            self.words.random_(-(1 << 63), None, generator=generator)  # every bit uniform: 8 independent bytes
        self.bytes = self.words.numpy().view(np.uint8)[:n]
        self.keep = self.words.view(torch.uint8)[:n].view(torch.bool)
        self.keep_np = self.keep.numpy()

    def compare(self, a: int, b: int) -> np.ndarray:
        """Elements a:b's keep flags, written over their bytes (a tie, byte == high, counts as kept until
        :meth:`resolve`); the ties' indices."""
        keep = self.keep_np[a:b]
        if self.t == 0 or self.t == _FULL:
            keep.fill(self.t == 0)
            return np.empty(0, dtype=np.intp)
        byte = self.bytes[a:b]
        ties = np.flatnonzero(byte == self.high) + a if self.low else np.empty(0, dtype=np.intp)
        np.greater_equal(byte, self.high, out=keep)
        return ties

    def resolve(self, ties: list[np.ndarray]) -> np.ndarray:
        """Draw the ties' 24 bits (in the order given) and drop those below the threshold's; their indices."""
        every = np.concatenate(ties) if ties else np.empty(0, dtype=np.intp)
        if not every.size:
            return every
        extra = torch.empty(every.size, dtype=torch.int64).random_(0, _LOW, generator=self.generator)
        dropped = every[extra.numpy() < self.low]
        self.keep_np[dropped] = False
        return dropped


def _ranges(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def keep_mask(shape: tuple[int, ...] | torch.Size, p: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """A CPU bool tensor of ``shape``, False (dropped) independently with probability ``drop_probability(p)``."""
    n = math.prod(shape)
    draw = _MaskDraw(n, p, generator)
    draw.resolve(_in_parallel(_ranges(n, _CHUNK), lambda share: [draw.compare(a, b) for a, b in share]))
    return draw.keep.view(shape)


def _scale_kept(x: torch.Tensor, keep: torch.Tensor, scale: float, out: torch.Tensor) -> None:
    """``out = x * keep * scale`` (contiguous tensors of one shape), as torch's dropout computes it."""
    if x.dtype in _NUMPY_DTYPES:
        xn, kn, on = x.numpy(), keep.numpy(), out.numpy()
        np.multiply(xn, kn, out=on)
        np.multiply(on, on.dtype.type(scale), out=on)
    else:
        torch.mul(x, keep, out=out).mul_(scale)


def _keep_in_place(x: torch.Tensor, keep: torch.Tensor) -> None:
    """``x *= keep`` for contiguous tensors of one shape."""
    if x.dtype in _NUMPY_DTYPES:
        np.multiply(x.numpy(), keep.numpy(), out=x.numpy())
    else:
        x.mul_(keep)


def _kept(x: torch.Tensor, keep: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out = x * keep`` for contiguous tensors of one shape; returns ``out``."""
    if x.dtype in _NUMPY_DTYPES:
        np.multiply(x.numpy(), keep.numpy(), out=out.numpy())
        return out
    return torch.mul(x, keep, out=out)


def _heads_last(x: torch.Tensor) -> torch.Tensor:
    """An empty (N, H, T, hd) tensor laid out as (N, T, H, hd): ``y.transpose(1, 2).reshape(N, T, H * hd)``, as
    the model takes it, is then a view, and so are the gradients' reshapes back into (N, T, 3D)."""
    n, h, t, hd = x.shape
    return torch.empty((n, t, h, hd), dtype=x.dtype).transpose(1, 2)


class _DropoutFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, p: float, generator: torch.Generator | None,
                inplace: bool) -> torch.Tensor:
        if inplace:
            ctx.mark_dirty(x)
            out = x
        else:
            x = x.detach().contiguous()
            out = torch.empty_like(x)
        scale = 1.0 / (1.0 - p)
        xf, of = x.view(-1), out.view(-1)
        draw = _MaskDraw(xf.numel(), p, generator)

        def run(share: list[tuple[int, int]]) -> list[np.ndarray]:
            ties = []
            for a, b in share:
                ties.append(draw.compare(a, b))
                _scale_kept(xf[a:b], draw.keep[a:b], scale, of[a:b])  # a tie as kept, for now
            return ties

        dropped = torch.from_numpy(draw.resolve(_in_parallel(_ranges(xf.numel(), _CHUNK), run)))
        of[dropped] = of[dropped] * 0.0  # x * 0 * scale, as where the byte alone dropped it
        keep = draw.keep.view(x.shape)
        ctx.save_for_backward(keep)
        ctx.scale = scale
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        (keep,) = ctx.saved_tensors
        grad = grad.contiguous()
        out = torch.empty_like(grad)
        gf, kf, of = grad.view(-1), keep.view(-1), out.view(-1)

        def run(share: list[tuple[int, int]]) -> list[None]:
            for a, b in share:
                _scale_kept(gf[a:b], kf[a:b], ctx.scale, of[a:b])
            return []

        _in_parallel(_ranges(gf.numel(), _CHUNK), run)
        return out, None, None, None


def dropout(x: torch.Tensor, p: float, training: bool = True, inplace: bool = False,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """``F.dropout`` with :func:`keep_mask`'s masks on the CPU (``F.dropout`` itself elsewhere). ``inplace``
    as ``F.dropout``'s: ``x`` itself becomes the output (where it is contiguous; a copy otherwise), which saves
    the output's allocation where ``x`` is an intermediate nothing else reads."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"dropout probability must be in [0, 1], got {p}")
    if not training or p == 0.0:
        return x
    if _implementation == "torch":  # nn.Dropout() as the model had it
        return F.dropout(x, p, training=True)
    if x.device.type != "cpu" or p == 1.0:
        return F.dropout(x, p, training=True, inplace=inplace)
    inplace = inplace and x.is_contiguous() and x.dtype in _NUMPY_DTYPES
    return _DropoutFunction.apply(x, p, generator, inplace)


class Dropout(nn.Module):
    """``nn.Dropout`` with :func:`dropout`'s cheap CPU masks (the same distribution, p quantized to 2^-32)."""

    def __init__(self, p: float = 0.5, inplace: bool = False) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p, self.inplace = p, inplace

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training, self.inplace)

    def extra_repr(self) -> str:
        return f"p={self.p}, inplace={self.inplace}"


class _Layout:
    """How an attention call splits its work: blocks of ``rows`` rows (every head), each in ``QUERY_TILES``
    tiles of consecutive queries. A tile reads only the keys up to the last one its queries may attend, so under
    a causal mask the first tile skips most of the second half of the keys. Also the boolean mask's rows that
    may attend no key (their probabilities are 0, as SDPA gives)."""

    def __init__(self, q: torch.Tensor, k: torch.Tensor, mask: torch.Tensor | None) -> None:
        n, h, t, hd = q.shape
        s = k.shape[2]
        self.n, self.h, self.t, self.s, self.hd, self.dtype = n, h, t, s, hd, q.dtype
        self.scale = 1.0 / math.sqrt(hd)
        self.rows = max(1, min(n, BLOCK_BYTES // max(1, h * t * s * q.element_size())))
        bounds = [round(x * t / QUERY_TILES) for x in range(QUERY_TILES + 1)]
        self.tiles = [(a, b) for a, b in itertools.pairwise(bounds) if b > a]
        self.per_tile = max(b - a for a, b in self.tiles)
        self.mask = None if mask is None else mask.numpy()
        self.empty: torch.Tensor | None = None
        if self.mask is not None:
            empty = ~self.mask.any(axis=-1, keepdims=True)
            if empty.any():
                self.empty = torch.from_numpy(empty)

    def extent(self, i: int, j: int, a: int, b: int) -> int:
        """1 + the last key any query a:b of rows i:j may attend (at least 1)."""
        if self.mask is None:
            return self.s
        cols: np.ndarray = np.asarray((self.mask if self.mask.shape[0] == 1 else self.mask[i:j])[:, :, a:b]
                                      .any(axis=(0, 1, 2)))
        if not cols.any():
            return 1
        return self.s if cols.size == 1 else max(1, self.s - int(np.argmax(cols[::-1])))

    def plan(self) -> list[tuple[int, int, list[tuple[int, int, int, int]]]]:
        """(i, j, [(a, b, key extent, offset into the keep mask) per tile]) of every block."""
        plan, offset = [], 0
        for i in range(0, self.n, self.rows):
            j = min(self.n, i + self.rows)
            tiles = []
            for a, b in self.tiles:
                e = self.extent(i, j, a, b)
                tiles.append((a, b, e, offset))
                offset += (j - i) * self.h * (b - a) * e
            plan.append((i, j, tiles))
        self.keep_size = offset
        return plan


class _Buffers:
    """One thread's reusable buffers for one tile (allocated once a call, so no tile pays for fresh pages), and
    the tile's arithmetic."""

    def __init__(self, layout: _Layout) -> None:
        self.layout = lo = layout
        rows, h, tq, s, hd, dtype = lo.rows, lo.h, lo.per_tile, lo.s, lo.hd, lo.dtype
        self.q, self.y, self.g, self.tmp = (torch.empty(rows * h * tq * hd, dtype=dtype) for _ in range(4))
        self.scores, self.probs = (torch.empty(rows * h * tq * s, dtype=dtype) for _ in range(2))
        self.kv_tmp = torch.empty(rows * h * s * hd, dtype=dtype)
        self.k, self.v, self.dk, self.dv = (torch.empty((rows, h, s, hd), dtype=dtype) for _ in range(4))
        self.bias = None
        if lo.mask is not None:
            self.bias = torch.empty((1 if lo.mask.shape[0] == 1 else rows, *lo.mask.shape[1:]), dtype=dtype)
            self.bias_np = self.bias.numpy()
            if lo.mask.shape[0] == 1:
                self._fill_bias(self.bias_np, lo.mask)

    @staticmethod
    def _fill_bias(bias: np.ndarray, mask: np.ndarray) -> None:
        """SDPA's additive form of a boolean mask: 0 where a query may attend, -inf elsewhere."""
        bias.fill(-np.inf)
        np.copyto(bias, 0.0, where=mask)

    @staticmethod
    def view(buffer: torch.Tensor, *shape: int) -> torch.Tensor:
        return buffer[: math.prod(shape)].view(shape)

    def load(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, i: int, j: int) -> None:
        """Rows i:j's keys and values into the buffers, and their bias."""
        m, mask = j - i, self.layout.mask
        self.kb, self.vb = self.k[:m].copy_(k[i:j]), self.v[:m].copy_(v[i:j])
        self.i, self.j = i, j
        if self.bias is not None and mask is not None and mask.shape[0] != 1:
            self._fill_bias(self.bias_np[:m], mask[i:j])

    def probs_of(self, q: torch.Tensor, a: int, b: int, e: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries a:b of the loaded rows (scaled) and their softmax probabilities over keys :e (rows with no
        allowed key are 0). The same arithmetic every time: backward's are bit-identical to forward's."""
        lo, i, j = self.layout, self.i, self.j
        m, tq = j - i, b - a
        qs = torch.mul(q[i:j, :, a:b], lo.scale, out=self.view(self.q, m, lo.h, tq, lo.hd))
        scores = torch.matmul(qs, self.kb[:, :, :e].transpose(-1, -2), out=self.view(self.scores, m, lo.h, tq, e))
        if self.bias is not None:
            scores.add_(self.bias[: m if self.bias.shape[0] > 1 else 1, :, a:b, :e])
        probs = torch._softmax(scores, -1, False, out=self.view(self.probs, m, lo.h, tq, e))
        if lo.empty is not None:
            probs.masked_fill_((lo.empty if lo.empty.shape[0] == 1 else lo.empty[i:j])[:, :, a:b], 0.0)
        return qs, probs


def _in_parallel(work: list[Any], run: Callable[[list[Any]], list[Any]]) -> list[Any]:
    """``run(share)`` for contiguous shares of ``work``, one per torch thread, each share on one thread; the
    results of every share, concatenated in the order of ``work``.

    Meanwhile torch's ops run single-threaded (its thread count is set to 1 and restored; a fresh thread takes
    the count at its first op), so that a block's serial parts (numpy's mask work) run side by side, as its
    products do."""
    threads = min(torch.get_num_threads(), len(work))
    if threads <= 1:
        return run(work)
    bounds = [round(x * len(work) / threads) for x in range(threads + 1)]

    def in_thread(share: list[Any]) -> list[Any]:
        with torch.no_grad():  # grad mode is per thread; the caller's (a Function's forward or backward) is off
            return run(share)

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(threads) as pool:
            futures = [pool.submit(in_thread, work[a:b]) for a, b in itertools.pairwise(bounds)]
            return [result for future in futures for result in future.result()]
    finally:
        torch.set_num_threads(before)


class _AttentionFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, p: float,
                generator: torch.Generator | None) -> torch.Tensor:
        keep_scale = 1.0 / (1.0 - p)
        layout = _Layout(q, k, mask)
        plan = layout.plan()
        draw = _MaskDraw(layout.keep_size, p, generator)  # every tile's bytes, in order, from torch's generator
        draw.resolve(_in_parallel(_ranges(layout.keep_size, _CHUNK), lambda share: [draw.compare(a, b)
                                                                                    for a, b in share]))
        keep = draw.keep
        out = _heads_last(q)
        h, hd = layout.h, layout.hd

        def run(share: list[Any]) -> list[None]:
            buf = _Buffers(layout)
            for i, j, tiles in share:
                m = j - i
                buf.load(q, k, v, i, j)
                for a, b, e, offset in tiles:
                    tq = b - a
                    _qs, probs = buf.probs_of(q, a, b, e)
                    _keep_in_place(probs, keep[offset : offset + m * h * tq * e].view(m, h, tq, e))
                    y = torch.matmul(probs, buf.vb[:, :, :e], out=buf.view(buf.y, m, h, tq, hd))
                    out[i:j, :, a:b].copy_(y.mul_(keep_scale))
            return []

        _in_parallel(plan, run)
        ctx.save_for_backward(q, k, v, mask, out, keep)
        ctx.keep_scale, ctx.plan, ctx.layout = keep_scale, plan, layout
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        q, k, v, _mask, out, keep = ctx.saved_tensors
        layout, keep_scale = ctx.layout, ctx.keep_scale
        h, hd = layout.h, layout.hd
        dq, dk, dv = (_heads_last(x) for x in (q, k, v))

        def run(share: list[Any]) -> list[None]:
            buf = _Buffers(layout)
            for i, j, tiles in share:
                m = j - i
                buf.load(q, k, v, i, j)
                dk_blk, dv_blk = buf.dk[:m].zero_(), buf.dv[:m].zero_()
                for a, b, e, offset in tiles:
                    tq = b - a
                    qs, probs = buf.probs_of(q, a, b, e)  # recomputed: bit-identical to forward's
                    blk = keep[offset : offset + m * h * tq * e].view(m, h, tq, e)
                    g = grad[i:j, :, a:b]
                    row_dot = torch.mul(g, out[i:j, :, a:b], out=buf.view(buf.tmp, m, h, tq, hd)).sum(-1, keepdim=True)
                    gk = torch.mul(g, keep_scale, out=buf.view(buf.g, m, h, tq, hd))  # rowsum above: dL/dP . P
                    kept = _kept(probs, blk, buf.view(buf.scores, m, h, tq, e))
                    dv_part = torch.matmul(kept.transpose(-1, -2), gk, out=buf.view(buf.kv_tmp, m, h, e, hd))
                    dv_blk[:, :, :e].add_(dv_part)
                    d_probs = torch.matmul(gk, buf.vb[:, :, :e].transpose(-1, -2), out=kept)  # dL/dP, where kept
                    _keep_in_place(d_probs, blk)  # dL/dP
                    d_scores = d_probs.sub_(row_dot).mul_(probs)  # softmax backward; 0 where masked
                    d_q = torch.matmul(d_scores, buf.kb[:, :, :e], out=buf.view(buf.y, m, h, tq, hd))
                    dq[i:j, :, a:b].copy_(d_q.mul_(layout.scale))
                    dk_blk[:, :, :e].add_(torch.matmul(d_scores.transpose(-1, -2), qs,
                                                       out=buf.view(buf.kv_tmp, m, h, e, hd)))
                dk[i:j].copy_(dk_blk)
                dv[i:j].copy_(dv_blk)
            return []

        _in_parallel(ctx.plan, run)
        return dq, dk, dv, None, None, None


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
              dropout_p: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """``softmax(q k^T / sqrt(hd), masked) @ v`` with dropout ``dropout_p`` on the probabilities.

    ``q`` (N, H, T, hd), ``k`` and ``v`` (N, H, S, hd), ``mask`` bool broadcastable to (N, H, T, S), True where
    a query may attend a key (SDPA's ``attn_mask`` rules). On the CPU with ``dropout_p > 0``: the explicit
    blocked computation above; otherwise ``F.scaled_dot_product_attention`` itself.
    """
    if dropout_p == 0.0 or q.device.type != "cpu" or _implementation == "torch":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)
    if not 0.0 < dropout_p < 1.0:
        raise ValueError(f"dropout probability must be in [0, 1), got {dropout_p}")
    if mask is not None:
        if mask.dtype != torch.bool:
            raise TypeError(f"attention: a boolean mask is supported, got {mask.dtype}")
        mask = mask.reshape((1,) * (4 - mask.dim()) + tuple(mask.shape))  # (N or 1, H or 1, T or 1, S or 1)
        if mask.shape[0] not in (1, q.shape[0]):
            raise ValueError(f"attention: mask rows {mask.shape[0]} for {q.shape[0]} queries' rows")
    with torch.autocast("cpu", enabled=False):  # the blocks write into buffers of q's dtype
        return _AttentionFunction.apply(q, k.to(q.dtype), v.to(q.dtype), mask, dropout_p, generator)
