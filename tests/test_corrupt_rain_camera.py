"""Rain (C): imgaug 0.4.0 RainLayer's drop gray level (KITTI-C ``ImageAddRain`` uses RainLayer) and
the brightness it gives KITTI frame 000008 against the official code."""
from __future__ import annotations

import numpy as np

from bfr.corrupt import weather
from bfr.corrupt.entries import weather as weather_entries

from _corrupt_frames import kitti_frame


def test_rain_drop_gray_follows_imgaug_rain_layer_by_hand():
    layer = np.zeros((4, 400), np.float32)
    assert weather.rain_drop_gray(layer) == 110.0  # no drops: the sum counts as 1, 130 mod 1 = 0
    layer[0, 0] = 20.0  # 3 channels: sum 60 -> 110 + 130 mod 60
    assert weather.rain_drop_gray(layer) == 120.0
    layer[0, 333] = 100.0  # only the first channel of pixel 333 is among the first 1000 values
    assert weather.rain_drop_gray(layer) == 110.0 + 130.0 % 160.0
    layer[0, 334] = 1000.0  # beyond the first 1000 values: ignored
    assert weather.rain_drop_gray(layer) == 240.0


def test_rain_camera_brightness_matches_the_official_on_000008():
    """Mean HSV value of KITTI-C Rain (C) on frame 000008 with the official code: 95.4 at severity 1,
    111.0 at severity 5. The layer is a re-implementation (other random streams and resampling), so
    the mean over 8 seeds must lie within 5 % of it: measured -0.7 % and -2.5 %, where a drop gray
    drawn from U(110, 240) gave -2.4 % and -8.1 %."""
    image = kitti_frame("000008").images["image_2"]
    for severity, official in ((1, 95.4), (5, 111.0)):
        p = weather_entries.RAIN_SEVERITIES[severity]
        values = [weather.kittic_tone(weather.rain_image(image, p["rain_density"], np.random.default_rng(seed)),
                                      p["gray"], p["value"]).max(axis=2).mean() for seed in range(8)]
        assert abs(np.mean(values) - official) < 0.05 * official, (severity, np.mean(values))
