"""rig check bench's rates: the exact interval it states with them."""

import pytest

from rig.bench.check import clopper_pearson


def test_the_clopper_pearson_interval():
    # the textbook values: 5 of 10, and none or all of 100 (the "rule of three" region)
    assert clopper_pearson(5, 10) == pytest.approx((0.187086, 0.812914), abs=1e-6)
    assert clopper_pearson(0, 100) == (0.0, pytest.approx(0.036217, abs=1e-6))
    assert clopper_pearson(100, 100) == (pytest.approx(0.963783, abs=1e-6), 1.0)
    assert clopper_pearson(0, 300)[1] < 0.0125
