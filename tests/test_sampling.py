"""The search's sampling helpers: cdf filtering drops the unlikely tokens, inverse-CDF sampling follows the draws."""

from __future__ import annotations

import torch

from comat_core.planning.sampling import expectation, filter_cdf, sample


def test_filter_cdf_drops_the_unlikely_tokens_below_the_threshold_as_the_trajectory_transformer() -> None:
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    # ascending running sums 0.05, 0.2, 0.5, 1.0: those below 0.6 are dropped, so only the 0.5 token stays
    assert torch.isfinite(filter_cdf(logits, 0.6))[0].tolist() == [True, False, False, False]
    assert torch.isfinite(filter_cdf(logits, 0.3))[0].tolist() == [True, True, False, False]
    assert torch.isfinite(filter_cdf(logits, 0.0)).all()  # nothing below 0
    assert torch.isfinite(filter_cdf(logits, 0.999999))[0].tolist() == [True, False, False, False]  # top kept


def test_sample_follows_its_draws_and_never_picks_a_filtered_token() -> None:
    probs = torch.tensor([[0.5, 0.3, 0.15, 0.05]]).repeat(4000, 1)
    draws = torch.rand(4000, generator=torch.Generator().manual_seed(0))
    tokens = sample(probs.log(), draws, 0.3)
    allowed = torch.isfinite(filter_cdf(probs[:1].log(), 0.3))[0]
    assert allowed[tokens].all()
    freq = torch.bincount(tokens, minlength=4).float() / 4000
    expected = torch.tensor([0.5, 0.3, 0.0, 0.0]) / 0.8
    assert torch.allclose(freq, expected, atol=0.03)
    assert torch.equal(sample(probs.log(), draws, 0.3), tokens)  # the draws alone decide


def test_sample_without_filter_matches_the_distribution() -> None:
    logits = torch.tensor([[0.0, 1.0, 2.0]]).repeat(6000, 1)
    tokens = sample(logits, torch.rand(6000, generator=torch.Generator().manual_seed(1)))
    freq = torch.bincount(tokens, minlength=3).float() / 6000
    assert torch.allclose(freq, logits[0].softmax(-1), atol=0.03)


def test_expectation_weights_centres_by_probability() -> None:
    logits = torch.log(torch.tensor([[0.25, 0.75]]))
    assert torch.allclose(expectation(logits, torch.tensor([[1.0, 3.0]])), torch.tensor([2.5]))
