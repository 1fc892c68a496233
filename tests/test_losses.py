"""The MIB loss functions against values worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_mib.nn import losses


def test_kl_of_standard_normal_is_zero():
    kl = losses.kl_to_standard_normal(th.zeros(4, 3), th.ones(4, 3))
    assert kl.shape == (4,)
    assert th.allclose(kl, th.zeros(4))


def test_kl_of_known_gaussians():
    # Shifted means, unit std: 0.5 * (1 + 4) = 2.5.
    assert losses.kl_to_standard_normal(th.tensor([[1.0, 2.0]]), th.ones(1, 2)).item() == pytest.approx(2.5)
    # Zero mean, std 2: 0.5 * (4 - 1 - 2 ln 2).
    expected = 0.5 * (4.0 - 1.0 - 2.0 * math.log(2.0))
    assert losses.kl_to_standard_normal(th.zeros(1, 1), th.full((1, 1), 2.0)).item() == pytest.approx(expected)
    # Per-sample, summed over dimensions: two rows, two different KLs.
    kl = losses.kl_to_standard_normal(th.tensor([[0.0, 0.0], [3.0, 0.0]]), th.ones(2, 2))
    assert kl.tolist() == pytest.approx([0.0, 4.5])


def test_info_nce_with_identity_weight_and_orthogonal_codes():
    codes = th.eye(3)
    # Logits = I: each row's cross-entropy is log(1 + 2 / e).
    expected = math.log(1.0 + 2.0 / math.e)
    assert losses.info_nce_bilinear(codes, codes, th.eye(3)).item() == pytest.approx(expected)
    scores = losses.bilinear_scores(codes, codes, th.eye(3))
    assert losses.contrastive_accuracy(scores).item() == 1.0
    # Scaling the codes by c makes the positives dominate: log(1 + 2 exp(-c^2)).
    assert losses.info_nce_bilinear(2 * codes, 2 * codes, th.eye(3)).item() == pytest.approx(math.log(1 + 2 * math.exp(-4)))


def test_info_nce_penalises_mismatched_pairs():
    codes = th.eye(3)
    shuffled = codes[[1, 2, 0]]
    # The positive scores 0 while one negative scores 1: log(e + 2) each row.
    assert losses.info_nce_bilinear(codes, shuffled, th.eye(3)).item() == pytest.approx(math.log(math.e + 2))
    assert losses.contrastive_accuracy(losses.bilinear_scores(codes, shuffled, th.eye(3))).item() == 0.0


def test_bilinear_scores_use_the_weight_matrix():
    queries, keys = th.tensor([[1.0, 0.0]]), th.tensor([[0.0, 1.0]])
    weight = th.tensor([[0.0, 3.0], [0.0, 0.0]])
    assert losses.bilinear_scores(queries, keys, weight).item() == pytest.approx(3.0)


def test_mib_objective_weights_the_kl():
    kl, info_nce = th.tensor([2.0, 4.0]), th.tensor(1.5)
    assert losses.mib_objective(kl, info_nce, kl_coef=0.5).item() == pytest.approx(0.5 * 3.0 + 1.5)
    assert losses.mib_objective(kl, info_nce, kl_coef=0.0).item() == pytest.approx(1.5)
