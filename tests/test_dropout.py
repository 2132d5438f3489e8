"""The model's dropout (``comat_core.model.dropout``): nn.Dropout's distribution and arithmetic from cheaper masks,
and the explicit attention that applies it to the attention probabilities."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F

from comat_core.model import dropout as D


@pytest.fixture
def two_threads() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def small_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Blocks of a few rows and three query tiles, so that small inputs cross block and tile boundaries."""
    monkeypatch.setattr(D, "BLOCK_BYTES", 4096)
    monkeypatch.setattr(D, "QUERY_TILES", 3)


def _within_binomial(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# -- the masks --


def test_drop_probability_is_p_quantized_to_2_to_the_minus_32() -> None:
    assert D.drop_threshold(0.1) == 429496730
    assert D.drop_probability(0.1) == 429496730 / 2**32
    assert abs(D.drop_probability(0.1) - 0.1) <= 2**-33
    assert D.drop_probability(0.5) == 0.5
    assert D.drop_probability(0.0) == 0.0 and D.drop_probability(1.0) == 1.0


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9, 25.5 / 256, 3 / 256, 1e-4])
def test_drop_fraction_matches_p(p: float) -> None:
    """Over 4M elements the dropped count is within 5 binomial sigmas of n p, also for a p whose top byte ties
    half of the time (25.5 / 256: the 24 extra bits decide) and for one that is a multiple of 2^-8."""
    torch.manual_seed(0)
    n = 4_000_000
    keep = D.keep_mask((n,), p)
    assert keep.dtype == torch.bool and keep.shape == (n,)
    assert _within_binomial(int((~keep).sum()), n, D.drop_probability(p))


def test_masks_are_independent_between_neighbours() -> None:
    """Neighbouring elements share a generator draw (8 bytes); pairs of them are both dropped p^2 of the time."""
    torch.manual_seed(1)
    p, n = 0.3, 4_000_000
    drop = ~D.keep_mask((n,), p)
    for step in (1, 4, 7, 8):
        both = int((drop[:-step:2] & drop[step::2]).sum()) if step % 2 else int((drop[:-step] & drop[step:]).sum())
        pairs = drop[:-step:2].numel() if step % 2 else drop[:-step].numel()
        assert _within_binomial(both, pairs, p * p), step


def test_no_drop_and_all_drop_thresholds() -> None:
    assert bool(D.keep_mask((10_000,), 1e-12).all())  # round(p * 2^32) == 0: nothing is dropped
    x = torch.randn(1000)
    assert torch.equal(D.dropout(x, 1.0), torch.zeros(1000))


# -- the dropout --


@pytest.mark.parametrize("p", [0.1, 0.37])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kept_values_are_scaled_exactly_as_nn_dropout(p: float, dtype: torch.dtype) -> None:
    torch.manual_seed(2)
    x = torch.randn(300_000, dtype=dtype)
    y = D.dropout(x, p)
    kept = y != 0
    assert torch.equal(y[kept], x[kept] * (1.0 / (1.0 - p)))
    assert _within_binomial(int((~kept).sum()), x.numel(), p)
    reference = F.dropout(x, p)  # torch's own kept values are the same product
    assert torch.equal(reference[reference != 0], x[reference != 0] * (1.0 / (1.0 - p)))


def test_gradient_is_mask_times_scale() -> None:
    """The gradient equals autograd's through an explicit mask multiply, and passes gradcheck."""
    p = 0.25
    x = torch.randn(4000, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(4000, dtype=torch.float64)
    y = D.dropout(x, p, generator=torch.Generator().manual_seed(3))
    (grad,) = torch.autograd.grad(y, x, upstream)
    mask = (y != 0).to(x.dtype)
    x2 = x.detach().clone().requires_grad_()
    (expected,) = torch.autograd.grad(x2 * mask * (1.0 / (1.0 - p)), x2, upstream)
    assert torch.equal(grad, expected)
    small = torch.randn(50, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: D.dropout(t, p, generator=torch.Generator().manual_seed(4)), (small,))


def test_inplace_dropout_writes_into_its_input() -> None:
    x = torch.randn(5000, requires_grad=True)
    h = x * 2.0
    y = D.dropout(h, 0.2, inplace=True, generator=torch.Generator().manual_seed(5))
    assert y is h
    y.sum().backward()
    assert x.grad is not None
    kept = y != 0
    assert torch.equal(x.grad[kept], torch.full_like(x.grad[kept], 2.0 * (1.0 / 0.8)))
    assert bool((x.grad[~kept] == 0).all())


def test_eval_mode_and_zero_p_are_identity() -> None:
    x = torch.randn(64, 8)
    layer = D.Dropout(0.1)
    assert layer.eval()(x) is x
    assert D.Dropout(0.0).train()(x) is x
    assert D.dropout(x, 0.5, training=False) is x
    assert not torch.equal(layer.train()(x), x)


def test_same_seed_same_mask_and_any_thread_count(two_threads: None) -> None:
    torch.manual_seed(7)
    a = D.keep_mask((700_000,), 0.1)
    torch.manual_seed(7)
    b = D.Dropout(0.1).train()(torch.ones(700_000)) != 0
    torch.manual_seed(8)
    c = D.keep_mask((700_000,), 0.1)
    torch.set_num_threads(1)
    torch.manual_seed(7)
    d = D.keep_mask((700_000,), 0.1)
    assert torch.equal(a, b) and torch.equal(a, d)
    assert not torch.equal(a, c)


def test_torch_implementation_is_nn_dropout() -> None:
    x = torch.randn(10_000)
    with D.use_implementation("torch"):
        assert D.implementation() == "torch"
        torch.manual_seed(9)
        ours = D.Dropout(0.3).train()(x)
    torch.manual_seed(9)
    assert torch.equal(ours, F.dropout(x, 0.3))
    assert D.implementation() == "fast"
    with pytest.raises(ValueError, match="implementation"), D.use_implementation("numpy"):
        pass


# -- attention with dropout on its probabilities --


def _qkv(n: int = 5, h: int = 3, t: int = 11, s: int = 11, hd: int = 8,
         dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
    torch.manual_seed(10)
    return tuple(torch.randn(n, h, x, hd, dtype=dtype, requires_grad=True) for x in (t, s, s))


def _masks(n: int = 5, t: int = 11, s: int = 11) -> dict[str, torch.Tensor | None]:
    torch.manual_seed(11)
    causal = torch.ones(t, s, dtype=torch.bool).tril()
    keys = torch.rand(n, 1, 1, s) > 0.3
    keys[..., 0] = True
    model_like = causal & keys  # the model's rules: causal, some keys never attended
    empty_row = model_like.clone()
    empty_row[2, 0, 4] = False  # a query that may attend nothing: SDPA gives 0
    return {"none": None, "causal shared": causal[None, None], "model": model_like, "empty row": empty_row,
            "random": torch.rand(n, 1, t, s) > 0.5}


def _explicit(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """The explicit path with nothing dropped (p = 0 into the Function itself)."""
    if mask is not None:
        mask = mask.reshape((1,) * (4 - mask.dim()) + tuple(mask.shape))
    return D._AttentionFunction.apply(q, k, v, mask, 0.0, None)


@pytest.mark.parametrize("blocks", ["one block", "small blocks"])
@pytest.mark.parametrize("name", list(_masks()))
def test_explicit_attention_without_dropout_equals_sdpa(name: str, blocks: str, request: pytest.FixtureRequest) -> None:
    if blocks == "small blocks":
        request.getfixturevalue("small_blocks")
    mask = _masks()[name]
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        q, k, v = (x.detach().to(dtype).requires_grad_() for x in _qkv())
        upstream = torch.randn(q.shape, dtype=dtype)
        ours = _explicit(q, k, v, mask)
        reference = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        torch.testing.assert_close(ours, reference, atol=tol, rtol=tol)
        grads = torch.autograd.grad(ours, (q, k, v), upstream)
        expected = torch.autograd.grad(reference, (q, k, v), upstream)
        for g, e in zip(grads, expected, strict=True):
            torch.testing.assert_close(g, e, atol=tol * 10, rtol=tol * 10)
    if name == "empty row":
        assert bool((ours[2, :, 4] == 0).all())


def test_explicit_attention_with_more_keys_than_queries(small_blocks: None) -> None:
    q, k, v = _qkv(t=6, s=13)
    mask = torch.rand(5, 1, 6, 13) > 0.4
    torch.testing.assert_close(_explicit(q, k, v, mask), F.scaled_dot_product_attention(q, k, v, attn_mask=mask))


def test_attention_at_dropout_zero_is_sdpa_itself() -> None:
    q, k, v = _qkv(dtype=torch.float32)
    mask = _masks()["model"]
    assert torch.equal(D.attention(q, k, v, mask, 0.0), F.scaled_dot_product_attention(q, k, v, attn_mask=mask))


@pytest.mark.parametrize("name", ["model", "causal shared", "none"])
def test_attention_dropout_gradient_passes_gradcheck(name: str, small_blocks: None) -> None:
    """With a fixed generator the function is deterministic: its backward is the derivative of its forward,
    through softmax, the dropped probabilities and the scale."""
    mask = _masks(n=3, t=7, s=7)[name]
    q, k, v = _qkv(n=3, h=2, t=7, s=7, hd=4)

    def fn(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return D.attention(q, k, v, mask, 0.3, generator=torch.Generator().manual_seed(12))

    assert torch.autograd.gradcheck(fn, (q, k, v))


def test_attention_dropout_drops_probabilities() -> None:
    """With one key per query (a diagonal mask) the probability is 1: the output is v / (1 - p) where kept and 0
    where dropped, the dropped share about p."""
    n, h, t, hd, p = 64, 4, 32, 8, 0.2
    v = torch.randn(n, h, t, hd)
    q, k = torch.randn(n, h, t, hd), torch.randn(n, h, t, hd)
    mask = torch.eye(t, dtype=torch.bool)[None, None]
    torch.manual_seed(13)
    y = D.attention(q, k, v, mask, p)
    kept = (y != 0).all(dim=-1)
    assert _within_binomial(int((~kept).sum()), n * h * t, p)
    torch.testing.assert_close(y[kept], (v * (1.0 / (1.0 - p)))[kept])
    assert bool((y[~kept] == 0).all())


def test_attention_dropout_same_seed_and_any_thread_count(two_threads: None) -> None:
    q, k, v = (x.detach().float() for x in _qkv(n=40, t=30, s=30))
    mask = _masks(n=40, t=30, s=30)["model"]
    torch.manual_seed(14)
    a = D.attention(q, k, v, mask, 0.1)
    torch.set_num_threads(1)
    torch.manual_seed(14)
    b = D.attention(q, k, v, mask, 0.1)
    torch.manual_seed(15)
    c = D.attention(q, k, v, mask, 0.1)
    assert torch.equal(a, b) and not torch.equal(a, c)
