"""Pose sets the tests of the information, the blind directions and the design share."""

import numpy as np

# a spread of poses: four inclination rings, azimuth and toolface stepping
CALIBRATION = np.array(
    [[a, i, (a + 45 * k) % 360] for k, (i, a) in enumerate(
        (i, a) for i in (-60, -20, 20, 60) for a in range(0, 360, 60))],
    float,
)  # fmt: skip
VALIDATION = np.array(
    [
        [0, 0, 0], [315, -10, 315], [90, -60, 0], [200, -75, 280],
        [300, 40, 60], [180, 60, 0], [45, 10, 45], [135, 75, 200],
    ],
    float,
)  # fmt: skip
