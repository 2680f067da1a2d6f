import numpy as np
import pytest

from export.train import TrainConfig, auto_crop, resolve_sizes


def _masks(sides, h=240, w=320):
    m = np.zeros((len(sides), h, w), np.uint8)
    for i, s in enumerate(sides):
        m[i, 50:50 + s, 60:60 + s // 2] = 1  # taller than wide: the larger side counts
    return m


def test_auto_crop_covers_the_object_with_margin():
    m = _masks([30] * 19 + [46])
    c = auto_crop(m)
    assert c % 32 == 0
    assert c >= 46 and c == 64  # q95 ~45 px * 1.4 = 63 -> 64


def test_auto_crop_grows_with_the_object():
    assert auto_crop(_masks([100] * 10)) == 160  # 140 -> next multiple of 32


def test_auto_crop_refuses_a_cache_without_the_object():
    with pytest.raises(ValueError, match="no frame"):
        auto_crop(np.zeros((3, 24, 32), np.uint8))


def test_resolve_sizes_keeps_pixels_per_step_and_explicit_values():
    m = _masks([40] * 10)
    cfg = resolve_sizes(TrainConfig(), m)
    assert cfg.crop == 64 and cfg.batch == 32  # 8 x 128^2 pixels per step
    fixed = resolve_sizes(TrainConfig(crop=96, batch=5), m)
    assert (fixed.crop, fixed.batch) == (96, 5)


def test_the_auto_crop_of_a_large_object_is_capped():
    m = _masks([100] * 10)  # auto_crop: 160 px
    cfg = resolve_sizes(TrainConfig(), m)
    assert cfg.crop == TrainConfig.max_crop == 96 and cfg.batch == round(8 * 128 ** 2 / 96 ** 2)
    assert resolve_sizes(TrainConfig(max_crop=0), m).crop == 160
    assert resolve_sizes(TrainConfig(crop=160), m).crop == 160  # an explicit crop is not capped
