"""tofjax.mapping.views: plans of a band of heights, and their images seen from above."""

import numpy as np

from tofjax.mapping import views
from tofjax.mapping.occupancy import FREE, OCCUPIED, UNSEEN, GridSpec

SPEC = GridSpec(0.1, (0, 0, 0), (6, 4, 5))   # x 0..0.6, y 0..0.4, z 0..0.5 m


def test_band_plan_occupied_beats_free_beats_unknown_within_the_band():
    s = np.zeros(SPEC.shape, np.uint8)
    s[1, 1, 2] = FREE
    s[1, 1, 3] = OCCUPIED      # same column, in the band: occupied
    s[2, 2, 2] = FREE
    s[3, 3, 0] = OCCUPIED      # below the band: not seen in the plan
    plan = views.band_plan(s, SPEC, (2, 1.0), 0.2, 0.4)   # layers 2 and 3 (centres 0.25, 0.35 m)
    assert plan.shape == (6, 4)
    assert plan[1, 1] == OCCUPIED and plan[2, 2] == FREE and plan[3, 3] == UNSEEN
    # up = -y: heights are -y, the plan's axes are x (rows) and z (columns)
    s2 = np.zeros(SPEC.shape, np.uint8)
    s2[4, 0, 3] = OCCUPIED
    plan2 = views.band_plan(s2, SPEC, (1, -1.0), -0.1, 0.0)
    assert plan2.shape == (6, 5) and plan2[4, 3] == OCCUPIED and plan2.sum() == OCCUPIED


def test_plan_image_is_not_mirrored_and_draws_the_path():
    plan = np.full((6, 4), FREE, np.uint8)
    plan[5, 3] = OCCUPIED       # x max, y max: top right when seen from above with z up
    img = views.plan_image(plan, SPEC, (2, 1.0), path_points=np.array([[0.05, 0.05, 0.2], [0.3, 0.2, 0.2]]))
    body = img[40:]             # below the legend strip
    scale = body.shape[1] // 6
    assert body.shape[:2] == (4 * scale, 6 * scale)
    assert (body[:scale, -scale:] == 0).all()                 # occupied cell, black, top right
    red = (body[..., 2] > 200) & (body[..., 0] < 50)
    ys, xs = np.nonzero(red)
    assert red.any() and ys.max() > 3 * scale and xs.min() < scale    # path starts at the bottom left
