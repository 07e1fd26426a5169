"""The task objects give a point tracker something to hold: no part is an exact copy of
another part of the same object, and every surface a stage servoes on has corners."""

import cv2
import mujoco
import numpy as np
import pytest

from robotap.sim import textures
from robotap.sim.config import SimConfig
from robotap.sim.physics import add_textured_material, build_world
from robotap.sim.tasks import make_task


def _world(name: str):
    task = make_task(name)
    return task, build_world(SimConfig(task=name), task.add_objects)


def _texture_faces(model: mujoco.MjModel, geom: str) -> list[bytes]:
    """The RGB texture of `geom`'s material, as one byte string per square face."""
    mat = model.geom_matid[model.geom(geom).id]
    tex = model.mat_texid[mat, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
    adr, h, w, c = (model.tex_adr[tex], model.tex_height[tex], model.tex_width[tex],
                    model.tex_nchannel[tex])
    img = model.tex_data[adr:adr + h * w * c].reshape(h, w, c)
    return [img[i:i + w].tobytes() for i in range(0, h, w)]


def test_insert_fixture_walls_and_faces_each_their_own():
    _, ph = _world("insert")
    faces = [f for i in range(4) for f in _texture_faces(ph.model, f"fixture_wall{i}")]
    assert len(faces) == 24 and len(set(faces)) == 24  # no face shows another's image
    peg_mat = ph.model.geom_matid[ph.model.geom("peg").id]
    # Repeated twice, the peg's top showed two copies of one patch 11 mm apart.
    assert tuple(ph.model.mat_texrepeat[peg_mat]) == (1.0, 1.0)


def _corners_on(name: str, body: str) -> int:
    task, ph = _world(name)
    task.reset(ph, 0)
    p = ph.body_position(body)
    # Where a press or an insertion servoes from: 0.25 m up, the body ahead in the view.
    ph.reset_robot(np.array([p[0], p[1] + 0.06, 0.25]), yaw=0.0)
    mujoco.mj_forward(ph.model, ph.data)
    mask = (ph.render_segmentation() == ph.model.body(body).id).astype(np.uint8)
    assert mask.sum() > 5000, f"{body} hardly in view"
    gray = cv2.cvtColor(ph.render(), cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, 500, 0.05, 5, mask=mask)
    return 0 if corners is None else len(corners)


@pytest.mark.parametrize("name, body, least", [("press_slide", "board", 150),
                                               ("insert", "fixture", 60)])
def test_servo_targets_have_corners(name, body, least):
    # The board with smooth noise alone had 10 such corners at 640x480: its points slid.
    assert _corners_on(name, body) >= least


def test_cube_faces_are_six_distinct_squares():
    faces = textures.cube_faces(7, (0.2, 0.5, 0.9), size=32)
    assert faces.shape == (6 * 32, 32, 3) and faces.dtype == np.uint8
    assert len({faces[i:i + 32].tobytes() for i in range(0, 6 * 32, 32)}) == 6
    np.testing.assert_array_equal(faces, textures.cube_faces(7, (0.2, 0.5, 0.9), size=32))


def test_a_cube_texture_of_another_shape_is_refused():
    spec = mujoco.MjSpec()
    with pytest.raises(ValueError, match="one square face or six stacked, not 64x32"):
        add_textured_material(spec, "bad", np.zeros((64, 32, 3), np.uint8), cube=True)
