"""The search's sampling helpers: cdf filtering keeps the likely tokens, inverse-CDF sampling follows the draws."""

from __future__ import annotations

import torch

from comat_core.planning.sampling import expectation, filter_cdf, sample


def test_filter_cdf_keeps_the_smallest_likely_set() -> None:
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    kept = torch.isfinite(filter_cdf(logits, 0.6))[0].tolist()
    assert kept == [True, True, False, False]  # the dropped 0.15 + 0.05 stay below 1 - 0.6; 0.8 >= 0.6 is kept
    assert torch.isfinite(filter_cdf(logits, 1.0)).all()


def test_sample_follows_its_draws_and_never_picks_a_filtered_token() -> None:
    probs = torch.tensor([[0.5, 0.3, 0.15, 0.05]]).repeat(4000, 1)
    draws = torch.rand(4000, generator=torch.Generator().manual_seed(0))
    tokens = sample(probs.log(), draws, 0.6)
    allowed = torch.isfinite(filter_cdf(probs[:1].log(), 0.6))[0]
    assert allowed[tokens].all()
    freq = torch.bincount(tokens, minlength=4).float() / 4000
    expected = torch.tensor([0.5, 0.3, 0.0, 0.0]) / 0.8
    assert torch.allclose(freq, expected, atol=0.03)
    assert torch.equal(sample(probs.log(), draws, 0.6), tokens)  # the draws alone decide


def test_sample_without_filter_matches_the_distribution() -> None:
    logits = torch.tensor([[0.0, 1.0, 2.0]]).repeat(6000, 1)
    tokens = sample(logits, torch.rand(6000, generator=torch.Generator().manual_seed(1)))
    freq = torch.bincount(tokens, minlength=3).float() / 6000
    assert torch.allclose(freq, logits[0].softmax(-1), atol=0.03)


def test_expectation_weights_centres_by_probability() -> None:
    logits = torch.log(torch.tensor([[0.25, 0.75]]))
    assert torch.allclose(expectation(logits, torch.tensor([[1.0, 3.0]])), torch.tensor([2.5]))
