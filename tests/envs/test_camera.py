"""Camera geometry: hand-computed projections and the renderer's pixel grid."""
import mujoco
import numpy as np
import pytest

from talker_rl.envs import MujocoCamera, camera_extrinsics, camera_intrinsics, project_points

_SCENE = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <camera name="down" pos="0 0 2" fovy="45"/>
    <camera name="side" pos="2 0 0.5" xyaxes="0 1 0 0 0 1"/>
    <geom type="plane" size="2 2 .1" rgba=".5 .5 .5 1"/>
    <body name="box" pos="0.2 -0.1 0.1">
      <geom type="box" size=".05 .05 .1" rgba="1 0 0 1"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_intrinsics_hand_computed(scene):
    model, _ = scene
    K = camera_intrinsics(model, 0, 60, 80)
    focal = 30.0 / np.tan(np.deg2rad(22.5))
    np.testing.assert_allclose(K, [[focal, 0, 39.5], [0, focal, 29.5], [0, 0, 1]])


def test_extrinsics_down_camera_is_opencv(scene):
    _, data = scene
    E = camera_extrinsics(data, 0)
    # A camera at z=2 looking down -z: world x -> image right, world y -> image up (v down).
    np.testing.assert_allclose(E[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(E[:3, 3], [0.0, 0.0, 2.0], atol=1e-12)


def test_principal_axis_projects_to_principal_point(scene):
    model, data = scene
    K = camera_intrinsics(model, 0, 60, 80)
    uv, depth = project_points([[0.0, 0.0, 0.5]], K, camera_extrinsics(data, 0))
    np.testing.assert_allclose(uv[0], [39.5, 29.5])
    np.testing.assert_allclose(depth, [1.5])


def test_offset_point_hand_computed(scene):
    model, data = scene
    K = camera_intrinsics(model, 0, 60, 80)
    uv, depth = project_points([[0.3, 0.2, 1.0]], K, camera_extrinsics(data, 0))
    focal = K[0, 0]
    # depth 1.0; +x -> right, +y -> up (smaller v)
    np.testing.assert_allclose(uv[0], [39.5 + focal * 0.3, 29.5 - focal * 0.2])
    np.testing.assert_allclose(depth, [1.0])


def test_point_behind_camera_is_nan(scene):
    model, data = scene
    K = camera_intrinsics(model, 0, 60, 80)
    uv, depth = project_points([[0.0, 0.0, 3.0]], K, camera_extrinsics(data, 0))
    assert depth[0] == pytest.approx(-1.0)
    assert np.isnan(uv).all()


@pytest.mark.parametrize("camera", ["down", "side"])
def test_render_matches_projection(scene, camera):
    model, data = scene
    cam = MujocoCamera(model, camera, 120, 160)
    try:
        images = cam.render(data)
    finally:
        cam.close()
    box = model.body("box").id
    seg = images["segmentation"]
    ys, xs = np.nonzero(seg == box)
    assert len(xs) > 50
    # the box's visible face centre: the side camera sees the x=+0.05 face, the down camera the top
    face = {"down": [0.2, -0.1, 0.2], "side": [0.25, -0.1, 0.1]}[camera]
    uv, depth = project_points([face], cam.intrinsics(), cam.extrinsics(data))
    # mask centroids are quantised (~0.6 px); the side view also sees a sliver of
    # the top face, which lifts its centroid ~1 px
    np.testing.assert_allclose(uv[0], [xs.mean(), ys.mean()], atol={"down": 0.75, "side": 1.5}[camera])
    # metric depth at the face centre equals the camera-frame z
    v, u = int(round(uv[0, 1])), int(round(uv[0, 0]))
    assert images["depth"][v, u] == pytest.approx(depth[0], abs=2e-3)
    # image and segmentation share one orientation: red under the mask
    rgb = images["rgb"][ys, xs].astype(float).mean(0)
    assert rgb[0] > 2 * rgb[1] and rgb[0] > 2 * rgb[2]
    assert (seg == -1).sum() + (seg == 0).sum() + len(xs) == seg.size


def test_unknown_camera_lists_available(scene):
    model, _ = scene
    with pytest.raises(ValueError, match=r"camera='nope'.*Available: \['down', 'side'\]"):
        MujocoCamera(model, "nope", 32, 32)
