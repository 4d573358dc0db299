"""Metrics on cases whose answer is known in closed form."""

import numpy as np
import pytest
import torch

from algorithms import metrics


def test_psnr_known_value_and_range_from_truth() -> None:
    ref = np.zeros((16, 16))
    ref[0, 0] = 2.0  # data range 2
    est = ref + 0.1  # MSE 0.01
    assert metrics.psnr(est, ref) == pytest.approx(10 * np.log10(4 / 0.01))
    # outliers in the estimate do not change the peak
    est2 = est.copy()
    est2[5, 5] = 100.0
    assert metrics.psnr(est2, ref) < metrics.psnr(est, ref)
    assert metrics.psnr(ref, ref) == float("inf")


def test_psnr_accepts_torch_and_rejects_shape_mismatch() -> None:
    ref = np.linspace(0, 1, 64).reshape(8, 8)
    assert metrics.psnr(torch.tensor(ref, dtype=torch.float32), ref) > 60
    with pytest.raises(ValueError, match="shape"):
        metrics.psnr(np.zeros((8, 7)), ref)
    with pytest.raises(ValueError, match="constant"):
        metrics.psnr(ref, np.ones((8, 8)))


def test_ssim_identity_and_degradation(rng: np.random.Generator) -> None:
    ref = np.zeros((32, 32))
    ref[8:24, 8:24] = 1.0
    assert metrics.ssim(ref, ref) == pytest.approx(1.0)
    noisy = ref + 0.3 * rng.standard_normal(ref.shape)
    s = metrics.ssim(noisy, ref)
    assert 0.0 < s < 0.8
    vol = np.zeros((9, 9, 9))
    vol[2:7, 2:7, 2:7] = 1
    assert metrics.ssim(vol, vol) == pytest.approx(1.0)


def test_residual_projection_error_with_and_without_operator() -> None:
    clean = np.ones((4, 6))
    assert metrics.residual_projection_error(clean + 0.5, clean) == pytest.approx(0.25)
    # (angles, 1, det) layout is accepted against (angles, det)
    assert metrics.residual_projection_error((clean + 0.5)[:, None, :], clean) == pytest.approx(
        0.25
    )

    class Doubler:
        device = torch.device("cpu")

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return 2 * x

    assert metrics.residual_projection_error(clean, clean, operator=Doubler()) == pytest.approx(1.0)


def test_dice_iou_known_overlap() -> None:
    a = np.zeros((10, 10), dtype=np.uint8)
    b = np.zeros((10, 10), dtype=np.uint8)
    a[:, :5] = 1  # 50 px
    b[:, 2:7] = 1  # 50 px, overlap 30
    assert metrics.dice(a, b, 1) == pytest.approx(2 * 30 / 100)
    assert metrics.iou(a, b, 1) == pytest.approx(30 / 70)
    assert metrics.dice(a, b, 7) == 1.0  # absent from both
    per = metrics.dice_per_label(a, b)
    assert set(per) == {1}
    assert metrics.iou_per_label(a, b, include_background=True)[0] == pytest.approx(30 / 70)


def test_correlation_and_volume_and_attenuation_error(rng: np.random.Generator) -> None:
    x = rng.standard_normal(100)
    assert metrics.correlation(3 * x + 1, x) == pytest.approx(1.0)
    assert metrics.correlation(-x, x) == pytest.approx(-1.0)
    a = np.zeros((10, 10), dtype=np.uint8)
    b = np.zeros((10, 10), dtype=np.uint8)
    a[:6] = 1
    b[:5] = 1
    assert metrics.volume_error(a, b, label=1) == pytest.approx(0.2)
    assert metrics.volume_error(a, b, voxel_volume=2.0) == pytest.approx(0.2)
    assert metrics.volume_error(9.0, 10.0) == pytest.approx(-0.1)
    assert metrics.attenuation_error([1.0, 2.0], [1.5, 2.0]) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        metrics.volume_error(a, np.zeros_like(b))
