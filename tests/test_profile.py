"""The density profile sampler (taichi_slides.paper.profile) on the engine.

At mu0 = 1 (hc = 2, sigma_c = 8) the steady state is uniform over the stable
configurations (docs/MODEL.md, exact checks), so every row's mean height is 1/2:
the sampled profile must be flat at 1/2 within its own errors, which also tests
that the batch-means errors are not too small.
"""
import numpy as np
import pytest

from taichi_slides.paper.profile import batch_means, sample_profile


@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_profile_at_mu0_1_is_one_half_in_every_row(boundary):
    L = 16
    prof = sample_profile(L, 1.0, replicas=2, seed=3, transient=0, samples=200, every=L * L,
                          boundary=boundary)
    z = (prof.h - 0.5) / prof.h_err
    # chi^2 of L rows against L degrees of freedom, within 4 of its sigmas (sqrt(2 L))
    assert np.sum(z**2) < L + 4 * np.sqrt(2 * L), z
    pooled_err = np.sqrt(np.sum(prof.h_err**2)) / L
    assert abs(prof.h.mean() - 0.5) < 4 * pooled_err
    assert prof.rows.tolist() == list(range(L)) and prof.samples == 200


def test_batch_means_of_independent_samples_give_the_standard_error():
    rng = np.random.default_rng(5)
    series = rng.normal(2.0, 1.0, size=(4, 1000, 3))
    mean, err = batch_means(series)
    assert np.allclose(err, 1 / np.sqrt(4000), rtol=0.35)   # 40 batch means: ~11 % scatter of err
    assert np.all(np.abs(mean - 2.0) < 4 * err)


def test_batch_means_refuses_too_few_samples_and_short_batches():
    with pytest.raises(ValueError, match="samples must be >= 10"):
        batch_means(np.zeros((1, 5, 3)))
    with pytest.raises(ValueError, match="span >= 8 L"):
        sample_profile(16, 1.0, transient=0, samples=20, every=64)
