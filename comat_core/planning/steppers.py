"""Token-by-token forward passes for the beam search.

Rows are grouped: group g is one agent of one request, and its beams are the rows ``g*B .. g*B + B - 1``.
``CachedStepper`` encodes each group's prefix (history + current observation) once and keeps only the
generated tokens' keys/values per beam; attention merges the two parts in one softmax, so the prefix is never
copied per beam. ``KernelStepper`` keeps the same cache in the native library's layouts and runs each token's
whole step in one call (the default on CPU); ``CachedStepper`` is its pure-torch counterpart, for other devices
and where the library is not available. ``NaiveStepper`` recomputes the whole sequence for every token, as the
original Trajectory Transformer did; it is the reference the tests and the benchmark compare with.
"""

from __future__ import annotations

import ctypes
import math
from abc import ABC, abstractmethod
from typing import cast

import torch
import torch.nn.functional as F

from comat_core import hardware
from comat_core.model import COMAT, ContextKV, KVCache
from comat_core.model.transformer import Block
from comat_core.planning import kernels

MIN_ROWS = 16
"""Below this many rows a CPU matrix product's rounding can change with the row count (above, it does not)."""


def _first_logits(model: COMAT, last_emb: torch.Tensor, t0: int, ctx: ContextKV | None, rows: int) -> torch.Tensor:
    """Logits after the prefix, ``rows`` identical rows per group (G * rows, V).

    Decoded on every row rather than once per group: a product over so few rows as there are groups rounds
    differently with their number, and a plan must not depend on what shares its batch.
    """
    return model.decode(last_emb.repeat_interleave(rows, dim=0), t0 - 1, ctx)[:, 0]


class Stepper(ABC):
    """One search's forward passes, a token at a time: every way of computing them is built from the same inputs
    and answers the same four calls, all the beam search asks of it.

    Built from the search's rows, G groups (one agent of one request each): ``prefix`` (G, T0) tokens (history
    and current observation), ``agent`` (G,), ``step_valid`` (G, window steps), ``encoded`` the model's pass over
    the prefix (embeddings and key/value cache), ``ctx`` the context each group attends to, ``rows`` the rows
    per group at the start (W * E), ``max_new`` the most tokens a row generates, ``expand_by`` E, and
    ``workspace`` the buffers reused from one search to the next (the native stepper takes its caches there).
    """

    def __init__(
        self,
        model: COMAT,
        prefix: torch.Tensor,
        agent: torch.Tensor,
        step_valid: torch.Tensor,
        encoded: tuple[torch.Tensor, KVCache],
        ctx: ContextKV | None,
        rows: int,
        max_new: int,
        expand_by: int = 1,
        workspace: Workspace | None = None,
    ) -> None:
        self.model, self.ctx_groups = model, ctx
        self.groups, self.t0 = prefix.shape
        self.agent_g, self.rows, self.e = agent, rows, expand_by
        self._build(prefix, step_valid, encoded, max_new, workspace)

    @abstractmethod
    def _build(self, prefix: torch.Tensor, step_valid: torch.Tensor, encoded: tuple[torch.Tensor, KVCache],
               max_new: int, workspace: Workspace | None) -> None:
        """Set up this stepper's caches (the inputs the base keeps are attributes already)."""

    @abstractmethod
    def first_logits(self, rows: int) -> torch.Tensor:
        """Logits after the prefix, ``rows`` identical rows per group (G * rows, V)."""

    @abstractmethod
    def select(self, index: torch.Tensor) -> None:
        """Keep rows ``index`` (flat, W per group, groups in order) as the beams of the next step."""

    @abstractmethod
    def expand(self) -> None:
        """Start a new step: every beam becomes E expansion rows."""

    @abstractmethod
    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        """Append one token per row (N,) at window position ``pos``; returns next-token logits (N, V)."""


class CachedStepper(Stepper):
    """Three-level key/value cache: prefix per group, completed steps per beam, the current step per expansion.

    During a step's action, reward and reward-to-go tokens there are ``W * E`` rows (each beam expanded E times);
    they share their beam's keys of the earlier steps, so those are stored once per beam (``W`` rows) and each
    expansion keeps only its own current-step tokens. ``select`` keeps the best expansions as the new beams
    (copying only the filled part of the beam cache); during the observation tokens there are ``W`` rows.
    Keys are stored transposed, (rows, H, hd, capacity), the layout the batched score products read fastest.
    """

    def _build(self, prefix: torch.Tensor, step_valid: torch.Tensor, encoded: tuple[torch.Tensor, KVCache],
               max_new: int, workspace: Workspace | None) -> None:
        cfg = self.model.config
        dtype = torch.float32  # attention runs in fp32 even for a bf16 model: its small products gain nothing
        dev = prefix.device
        emb, cache = encoded  # model.prefix over the whole prefix, computed once by the planner
        # Heads lead every layout below, so no score or weight tensor is ever transposed and copied.
        self.pk = [k.permute(1, 0, 3, 2).float().contiguous() for k in cache.k]  # per layer (H, G, hd, T0)
        self.pv = [v.transpose(0, 1).float().contiguous() for v in cache.v]  # per layer (H, G, T0, hd)
        self.p_bias = torch.zeros(self.groups, 1, self.t0, device=dev, dtype=torch.float32)
        self.p_bias.masked_fill_(~cache.key_ok[:, None, :], float("-inf"))  # (G, 1, T0)
        self.last_emb = emb[:, -1:]  # (G, 1, D)
        self.hd = cfg.n_embd // cfg.n_head
        self.beams = self.groups * self.rows // self.e
        self.beam_keys, self.beam_values = self._buffers(self.beams, max_new, dtype, dev)
        self.spare_keys, self.spare_values = self._buffers(self.beams, max_new, dtype, dev)
        self.beam_ok = torch.zeros(max_new, dtype=torch.bool, device=dev)
        self.beam_len = 0
        self.exp_keys, self.exp_values = self._buffers(self.beams * self.e, cfg.act_dim + 2, dtype, dev)
        self.exp_ok = torch.zeros(cfg.act_dim + 2, dtype=torch.bool, device=dev)
        self.exp_len = 0
        self.expanding = True  # a search starts with its first step's action tokens
        self.scale = 1.0 / math.sqrt(self.hd)

    def _buffers(
        self, rows: int, capacity: int, dtype: torch.dtype, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.model.config
        keys = torch.empty(cfg.n_layer, cfg.n_head, rows, self.hd, capacity, device=device, dtype=dtype)
        values = torch.empty(cfg.n_layer, cfg.n_head, rows, capacity, self.hd, device=device, dtype=dtype)
        return keys, values  # never read past what was written: no need to clear

    def first_logits(self, rows: int) -> torch.Tensor:
        """Logits after the prefix, ``rows`` identical rows per group (G * rows, V)."""
        return _first_logits(self.model, self.last_emb, self.t0, self.ctx_groups, rows)

    def select(self, index: torch.Tensor) -> None:
        """Keep expansions ``index`` (flat rows, W per group, groups in order) as the beams of the next step."""
        n, m = self.beam_len, self.exp_len
        parent = torch.div(index, self.e, rounding_mode="floor")  # the beam each kept expansion came from
        # The position axis: last for the transposed keys, second to last for the values.
        for src, exp, dst, axis in ((self.beam_keys, self.exp_keys, self.spare_keys, -1),
                                    (self.beam_values, self.exp_values, self.spare_values, -2)):
            if n:
                dst.narrow(axis, 0, n).copy_(src.narrow(axis, 0, n).index_select(2, parent))
            dst.narrow(axis, n, m).copy_(exp.narrow(axis, 0, m).index_select(2, index))
        self.beam_keys, self.spare_keys = self.spare_keys, self.beam_keys
        self.beam_values, self.spare_values = self.spare_values, self.beam_values
        self.beam_ok[n : n + m] = self.exp_ok[:m]
        self.beam_len, self.exp_len = n + m, 0
        self.expanding, self.rows = False, index.numel() // self.groups

    def expand(self) -> None:
        """Start a new step: every beam becomes E expansion rows (nothing is copied)."""
        self.expanding, self.rows = True, self.rows * self.e

    def _attend(self, layer: int, q: torch.Tensor) -> torch.Tensor:
        """Attention of the new tokens ``q`` (H, N, hd) over prefix, beam and expansion keys in one softmax."""
        g, (h, n, hd) = self.groups, q.shape
        e = self.e if self.expanding else 1
        s_p = torch.matmul(q.view(h, g, n // g, hd), self.pk[layer]) + self.p_bias  # (H, G, B, T0)
        parts = [s_p.view(h, n, self.t0)]
        nb, ne = self.beam_len, self.exp_len if self.expanding else 0
        if nb:
            qb = q.view(h, n // e, e, hd)  # an expansion shares its beam's keys
            s_b = torch.matmul(qb, self.beam_keys[layer, :, :, :, :nb])  # (H, beams, E, nb)
            parts.append(s_b.view(h, n, nb).masked_fill(~self.beam_ok[:nb], float("-inf")))
        if ne:
            # At most act_dim + 2 keys: a broadcast product beats a batched matmul of 1 x ne matrices here.
            s_e = (q[..., None] * self.exp_keys[layer, :, :, :, :ne]).sum(dim=-2)  # (H, N, ne)
            parts.append(s_e.masked_fill(~self.exp_ok[:ne], float("-inf")))
        w = torch.softmax(torch.cat(parts, dim=-1) * self.scale, dim=-1)  # (H, N, T0 + nb + ne)
        out = torch.matmul(w[..., : self.t0].view(h, g, n // g, self.t0), self.pv[layer]).view(h, n, hd)
        if nb:
            w_b = w[..., self.t0 : self.t0 + nb].view(h, n // e, e, nb)
            out = out + torch.matmul(w_b, self.beam_values[layer, :, :, :nb]).view(h, n, hd)
        if ne:
            out = out + (w[..., self.t0 + nb :, None] * self.exp_values[layer, :, :, :ne]).sum(dim=-2)
        return out  # (H, N, hd)

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        """Append one token per row (N,) at window position ``pos``; returns next-token logits (N, V)."""
        model = self.model
        agent = self.agent_g.repeat_interleave(self.rows)
        x = model.embed(tokens[:, None], agent, pos)[:, 0]  # (N, D)
        ok = bool(model.key_ok(torch.ones(1, 1, dtype=torch.bool, device=x.device), pos)[0, 0])
        keys, values, t = (
            (self.exp_keys, self.exp_values, self.exp_len) if self.expanding
            else (self.beam_keys, self.beam_values, self.beam_len)
        )
        (self.exp_ok if self.expanding else self.beam_ok)[t] = ok
        if self.expanding:
            self.exp_len = t + 1
        else:
            self.beam_len = t + 1
        n, d = x.shape
        for i, blk in enumerate(model.blocks):
            block = cast(Block, blk)
            h = block.attn.n_head
            qkv = block.attn.qkv(block.ln_1(x)).float().view(n, 3, h, d // h).permute(1, 2, 0, 3)  # (3, H, N, hd)
            keys[i, :, :, :, t] = qkv[1]
            values[i, :, :, t] = qkv[2]
            y = self._attend(i, qkv[0].contiguous()).transpose(0, 1).reshape(n, d).to(x.dtype)  # (N, D)
            x = x + block.attn.proj(y)
            x = x + block.mlp(block.ln_2(x))
        emb = model.ln_f(x)[:, None]
        return model.decode(emb, pos, ctx)[:, 0]


class NaiveStepper(Stepper):
    """Recompute every row's full sequence for each new token (reference implementation)."""

    def _build(self, prefix: torch.Tensor, step_valid: torch.Tensor, encoded: tuple[torch.Tensor, KVCache],
               max_new: int, workspace: Workspace | None) -> None:
        self.prefix, self.step_valid = prefix, step_valid
        self.generated = torch.zeros(self.groups * self.rows, 0, dtype=torch.long, device=prefix.device)

    def _forward(self, seq: torch.Tensor, group: torch.Tensor, ctx: ContextKV | None, rows: int = 1) -> torch.Tensor:
        model = self.model
        valid = model.token_valid(self.step_valid.index_select(0, group), seq.shape[1])
        emb = model.trunk(seq, self.agent_g.index_select(0, group), valid)
        return model.decode(emb[:, -1:].repeat_interleave(rows, dim=0), seq.shape[1] - 1, ctx)[:, 0]

    def first_logits(self, rows: int) -> torch.Tensor:
        group = torch.arange(self.groups, device=self.prefix.device)
        return self._forward(self.prefix, group, self.ctx_groups, rows)

    def select(self, index: torch.Tensor) -> None:
        self.generated = self.generated.index_select(0, index)
        self.rows = index.numel() // self.groups

    def expand(self) -> None:
        self.generated = self.generated.repeat_interleave(self.e, dim=0)
        self.rows *= self.e

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        self.generated = torch.cat([self.generated, tokens[:, None]], dim=1)
        group = torch.arange(self.groups, device=tokens.device).repeat_interleave(self.rows)
        seq = torch.cat([self.prefix.index_select(0, group), self.generated], dim=1)
        return self._forward(seq, group, ctx)


def supports(model: COMAT) -> bool:
    """Whether :class:`KernelStepper` can run ``model``: fp32 or bf16, head size a multiple of 16 up to 128, at
    most 64 layers, 1024 wide and a window of 1000 tokens (the library's limits); bf16 only where the BLAS has a
    bf16 product."""
    cfg = model.config
    lib = kernels.load()
    dtype_ok = model.pos_emb.dtype == torch.float32 or (
        model.pos_emb.dtype == torch.bfloat16 and lib is not None and lib.blas[1] != 0)
    return (dtype_ok and (cfg.n_embd // cfg.n_head) % 16 == 0
            and cfg.n_embd // cfg.n_head <= 128 and cfg.n_layer <= 64 and cfg.n_embd <= 1024
            and cfg.block_size <= 1000 and cfg.n_adj * cfg.context_len <= 1000)


class Workspace:
    """Buffers reused from one search to the next (one workspace per thread).

    A search's caches are tens of MB; allocated afresh for every plan, each page is faulted in and zeroed by the
    OS on first touch, which costs more than the search's own copies into it.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def take(self, name: str, shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """A buffer of ``shape`` (uninitialised), the same memory as the last ``take`` of ``name``."""
        numel = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.numel() < numel or buf.dtype != dtype:
            buf = self._buffers[name] = torch.empty(numel, dtype=dtype)
        return buf[:numel].view(shape)

    def nbytes(self) -> int:
        """Bytes this workspace holds."""
        return sum(b.numel() * b.element_size() for b in self._buffers.values())

    def clear(self) -> int:
        """Drop every buffer (a search that took one keeps it until it ends); returns the bytes dropped."""
        held = self.nbytes()
        self._buffers = {}
        return held


class KernelStepper(Stepper):
    """The cached search with each token's whole incremental step in one native call (CPU, see ``kernels``).

    Same cache levels as :class:`CachedStepper` (prefix per group, completed steps per beam, the current step per
    expansion), in the library's layouts: prefix and beam keys in tiles of 16 positions, the rest position-major,
    all in the model's dtype (a bf16 model's keys and values are bf16 already). One call runs the embedding,
    every block, the final norm and the decoder for all rows, with the GIL released, so the search threads of
    ``Planner(workers=N)`` run in parallel. Results equal :class:`CachedStepper`'s up to float rounding.
    """

    _BLOCK = 16  # the library's key tile (BLOCK in token_step.c)

    def _build(self, prefix: torch.Tensor, step_valid: torch.Tensor, encoded: tuple[torch.Tensor, KVCache],
               max_new: int, workspace: Workspace | None) -> None:
        model, ctx, rows = self.model, self.ctx_groups, self.rows
        lib = kernels.load()
        if lib is None or prefix.device.type != "cpu" or not supports(model):
            raise RuntimeError(f"native stepper unavailable here ({kernels.status()}), or model/device unsupported")
        self.lib = lib
        cfg = model.config
        self.dtype = model.pos_emb.dtype
        tile, g, h, hd, t0 = self._BLOCK, self.groups, cfg.n_head, cfg.n_embd // cfg.n_head, self.t0
        ws = workspace or Workspace()
        emb, cache = encoded
        self.last_emb = emb[:, -1:]  # (G, 1, D)
        cap_p = -(-t0 // tile) * tile
        self.pk = ws.take("prefix_k", (cfg.n_layer, g, h, cap_p, hd), self.dtype).zero_()
        self.pv = ws.take("prefix_v", (cfg.n_layer, g, h, cap_p, hd), self.dtype).zero_()
        for i in range(cfg.n_layer):
            keys = self.pk[i].view(g, h, cap_p // tile, hd, tile)  # tiles: (position // 16, dim, position % 16)
            keys.copy_(F.pad(cache.k[i][:, :, :t0], (0, 0, 0, cap_p - t0)).view(g, h, cap_p // tile, tile, hd)
                       .transpose(-1, -2))
            self.pv[i, :, :, :t0] = cache.v[i][:, :, :t0]
        self.p_bias = torch.full((g, cap_p), float("-inf"))
        self.p_bias[:, :t0].masked_fill_(cache.key_ok[:, :t0], 0.0)
        # Generated tokens are valid; only reward-to-go positions are never attended. Window position p's bias
        # (with a tile's room past the window: beam scores are read by whole tiles).
        cols = torch.arange(cfg.block_size + 2 * tile) % cfg.transition_dim
        self.pos_bias = torch.zeros(cols.numel()).masked_fill_(model.is_rtg.cpu()[cols], float("-inf"))
        beams, n_max = g * rows // self.e, g * rows
        self.cap_b, self.cap_e = -(-max_new // tile) * tile, cfg.act_dim + 2
        self.beam_kv = self._buffers(ws, "beam", beams, self.cap_b)
        self.spare_kv = self._buffers(ws, "spare", beams, self.cap_b)
        self.exp_kv = self._buffers(ws, "expansion", n_max, self.cap_e)
        self.beam_len = self.exp_len = 0
        self.expanding = True  # a search starts with its first step's action tokens
        d = cfg.n_embd
        self.scratch = {name: ws.take(name, (n_max, width), self.dtype)
                        for name, width in (("x", d), ("h", d), ("y", d), ("qkv", 3 * d), ("hidden", 4 * d))}
        self.acc = ws.take("acc", (n_max, max(4 * d, cfg.vocab_size)))  # fp32 products before bias and rounding
        self.logits = ws.take("logits", (n_max, cfg.vocab_size), self.dtype)
        self._row_base: dict[int, torch.Tensor] = {}
        self._m = self._describe(ctx)
        self._ptrs()

    def _buffers(self, ws: Workspace, name: str, rows: int, capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.model.config
        shape = (cfg.n_layer, rows, cfg.n_head, capacity, cfg.n_embd // cfg.n_head)
        return ws.take(f"{name}_k", shape, self.dtype), ws.take(f"{name}_v", shape, self.dtype)  # read once written

    def _describe(self, ctx: ContextKV | None) -> kernels.Model:
        """The C description of the model, its caches and buffers (pointers into tensors this stepper keeps)."""
        model, cfg, lib = self.model, self.model.config, self.lib
        m = kernels.Model()
        m.n_layer, m.d, m.heads, m.vocab = cfg.n_layer, cfg.n_embd, cfg.n_head, cfg.vocab_size
        m.transition_dim, m.bf16, m.t0, m.cap_p = cfg.transition_dim, int(self.dtype == torch.bfloat16), self.t0, \
            self.pk.shape[3]
        m.cap_b, m.cap_e, m.eps = self.cap_b, self.cap_e, model.ln_f.eps
        m.scale = 1.0 / math.sqrt(cfg.n_embd // cfg.n_head)
        m.sgemm, m.gemm_bf16 = lib.blas
        self.head_b = model.head_b.masked_fill(~model.head_mask, float("-inf"))  # the decoder's mask, folded in
        ptr = torch.Tensor.data_ptr
        m.tok_emb, m.pos_emb, m.head_w, m.head_b = (ptr(t) for t in (model.tok_emb.weight, model.pos_emb,
                                                                      model.head_w, self.head_b))
        for i, blk in enumerate(model.blocks):
            b = cast(Block, blk)
            for field, t in (("ln1_w", b.ln_1.weight), ("ln1_b", b.ln_1.bias), ("qkv_w", b.attn.qkv.weight),
                             ("qkv_b", b.attn.qkv.bias), ("proj_w", b.attn.proj.weight), ("proj_b", b.attn.proj.bias),
                             ("ln2_w", b.ln_2.weight), ("ln2_b", b.ln_2.bias), ("fc_w", b.mlp.fc.weight),
                             ("fc_b", b.mlp.fc.bias), ("fc2_w", b.mlp.proj.weight), ("fc2_b", b.mlp.proj.bias)):
                getattr(m, field)[i] = ptr(t)
            m.pk[i], m.pv[i] = ptr(self.pk[i]), ptr(self.pv[i])
        m.lnf_w, m.lnf_b = ptr(model.ln_f.weight), ptr(model.ln_f.bias)
        m.dec_ln_w, m.dec_ln_b = ptr(model.dec_ln.weight), ptr(model.dec_ln.bias)
        m.dec_fc_w, m.dec_fc_b = ptr(model.dec_fc.weight), ptr(model.dec_fc.bias)
        agg = model.aggregator
        if agg is not None and ctx is not None:
            self.ck, self.cv = ctx.k.to(self.dtype).contiguous(), ctx.v.to(self.dtype).contiguous()  # (G, H, K, hd)
            self.c_bias = torch.zeros(ctx.ok.shape).masked_fill_(~ctx.ok, float("-inf"))  # (G, K)
            m.ck, m.cv, m.cbias, m.ctx_k = ptr(self.ck), ptr(self.cv), ptr(self.c_bias), self.ck.shape[2]
            m.agg_ln_w, m.agg_ln_b = ptr(agg.ln.weight), ptr(agg.ln.bias)
            m.agg_qkv_w, m.agg_qkv_b = ptr(agg.qkv.weight), ptr(agg.qkv.bias)
            m.agg_proj_w, m.agg_proj_b = ptr(agg.proj.weight), ptr(agg.proj.bias)
        m.pbias, m.pos_bias = ptr(self.p_bias), ptr(self.pos_bias)
        m.x, m.h, m.y, m.qkv, m.hidden = (ptr(self.scratch[k]) for k in ("x", "h", "y", "qkv", "hidden"))
        m.acc, m.acc_width, m.logits = ptr(self.acc), self.acc.shape[1], ptr(self.logits)
        return m

    def _ptrs(self) -> None:
        """Point the description at the current beam buffers (``select`` swaps them)."""
        for i in range(self.model.config.n_layer):
            self._m.bk[i], self._m.bv[i] = self.beam_kv[0][i].data_ptr(), self.beam_kv[1][i].data_ptr()
            self._m.ek[i], self._m.ev[i] = self.exp_kv[0][i].data_ptr(), self.exp_kv[1][i].data_ptr()

    def first_logits(self, rows: int) -> torch.Tensor:
        """Logits after the prefix, ``rows`` identical rows per group (G * rows, V), as :class:`CachedStepper`."""
        return _first_logits(self.model, self.last_emb, self.t0, self.ctx_groups, rows)

    def select(self, index: torch.Tensor) -> None:
        """Keep expansions ``index`` (flat rows, W per group, groups in order) as the beams of the next step."""
        n, m = self.beam_len, self.exp_len
        index = index.contiguous()
        parent = torch.div(index, self.e, rounding_mode="floor")  # the beam each kept expansion came from
        cfg, k = self.model.config, index.numel()
        heads, hd = cfg.n_head, cfg.n_embd // cfg.n_head
        # Beam keys are tiled, expansion keys and all values position-major (see token_step.c).
        for tiled, src, exp, dst in zip((1, 0), self.beam_kv, self.exp_kv, self.spare_kv, strict=True):
            for rows_from, part, cap, at, length, src_tiled in (
                (parent, src, self.cap_b, 0, n, tiled), (index, exp, self.cap_e, n, m, 0)
            ):
                if length and self.lib.gather(
                    dst.data_ptr(), part.data_ptr(), rows_from.data_ptr(), k, cfg.n_layer, heads, hd,
                    dst.element_size(), part.shape[1], cap, dst.shape[1], self.cap_b, at, length, src_tiled, tiled,
                ):
                    raise RuntimeError("gather rejected its sizes")
        self.beam_kv, self.spare_kv = self.spare_kv, self.beam_kv
        self.beam_len, self.exp_len = n + m, 0
        self.expanding, self.rows = False, index.numel() // self.groups
        self._ptrs()

    def expand(self) -> None:
        """Start a new step: every beam becomes E expansion rows (nothing is copied)."""
        self.expanding, self.rows = True, self.rows * self.e

    def _bases(self, n: int) -> torch.Tensor:
        """Each of ``n`` rows' first embedding row: (agent * C) * V."""
        base = self._row_base.get(n)
        if base is None:
            cfg = self.model.config
            agents = self.agent_g.repeat_interleave(n // self.groups)
            base = self._row_base[n] = (agents * cfg.transition_dim * cfg.vocab_size).contiguous()
        return base

    def step(self, tokens: torch.Tensor, pos: int, ctx: ContextKV | None) -> torch.Tensor:
        """Append one token per row (N,) at window position ``pos``; returns next-token logits (N, V)."""
        n = tokens.shape[0]
        if self.expanding:
            self.exp_len += 1
        else:
            self.beam_len += 1
        self._m.row_base = self._bases(n).data_ptr()
        tokens = tokens.contiguous()
        if self.lib.token_step(
            ctypes.byref(self._m), n, self.rows, self.e if self.expanding else 1, int(self.expanding),
            self.beam_len, self.exp_len if self.expanding else 0, pos, tokens.data_ptr(),
        ):
            raise RuntimeError("token_step rejected its sizes or tokens")
        return self.logits[:n].clone()  # the buffer is rewritten by the next step

    def top1_run(self, first: torch.Tensor, pos: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Append ``n`` tokens per beam row, ``first`` (N,) and then each next token top-1, from window position
        ``pos``: the same tokens and logits as ``n`` calls of :meth:`step` with an argmax between them, in one
        native call that takes the rows a chunk at a time through all ``n`` tokens, so that a chunk's caches stay
        in the core's cache. Returns the tokens (N, n) and the logits after the last one (N, V)."""
        assert not self.expanding, "a top-1 run appends to beams, not to expansions"
        rows = first.shape[0]
        self._m.row_base = self._bases(rows).data_ptr()
        tokens = torch.empty(n, rows, dtype=torch.int64)
        tokens[0] = first
        if self.lib.token_run(ctypes.byref(self._m), rows, self.rows, self.beam_len, pos, n, tokens.data_ptr(),
                              self._chunk_rows(n)):
            raise RuntimeError("token_run rejected its sizes or tokens")
        self.beam_len += n
        return tokens.t(), self.logits[:rows].clone()

    def _chunk_rows(self, n: int) -> int:
        """Rows per chunk of a top-1 run: as many whole groups as keep a chunk's beam and prefix keys and values
        within half the L2 cache, at least one, and at least MIN_ROWS rows where the search has them, so that
        every row rounds alike whatever its chunk. (Chunks of part of a group, which the library also takes,
        keep less in cache than they lose in the matrix products' speed.)"""
        cfg, per = self.model.config, self.rows
        per_position = cfg.n_layer * 2 * cfg.n_embd * self.logits.element_size()  # keys and values, every layer
        groups = hardware.l2_cache_bytes() // 2 // (per_position * (per * (self.beam_len + n) + self.pk.shape[3]))
        return per * min(max(groups, 1, -(-MIN_ROWS // per)), self.groups)
