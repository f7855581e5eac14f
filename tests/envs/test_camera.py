"""Camera geometry: hand-computed projections and the renderer's pixel grid."""
import mujoco
import numpy as np
import pytest

from talker_rl.envs import RENDER_PRESETS, MujocoCamera, camera_extrinsics, camera_intrinsics, project_points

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


@pytest.mark.parametrize("preset", RENDER_PRESETS)
@pytest.mark.parametrize("camera", ["down", "side"])
def test_render_matches_projection(scene, camera, preset):
    model, data = scene
    cam = MujocoCamera(model, camera, 120, 160, preset=preset)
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


def test_unknown_preset(scene):
    model, _ = scene
    with pytest.raises(ValueError, match=r"render_preset must be one of \['fast', 'quality'\], got 'pretty'"):
        MujocoCamera(model, "down", 32, 32, preset="pretty")


def _count_gl_calls(monkeypatch):
    calls = {"render": 0, "read": 0}
    render, read = mujoco.mjr_render, mujoco.mjr_readPixels

    def counting_render(*args):
        calls["render"] += 1
        return render(*args)

    def counting_read(*args):
        calls["read"] += 1
        return read(*args)

    monkeypatch.setattr(mujoco, "mjr_render", counting_render)
    monkeypatch.setattr(mujoco, "mjr_readPixels", counting_read)
    return calls


@pytest.mark.parametrize(
    "preset, request_, passes",
    [
        ("fast", dict(segmentation=False), 1),  # RGB and depth from one pass, one read
        ("fast", dict(), 2),  # + the segmentation pass
        ("fast", dict(rgb=False, segmentation=False), 1),
        ("fast", dict(depth=False, segmentation=False), 1),
        ("quality", dict(segmentation=False), 2),  # depth from the flat pass
        ("quality", dict(), 2),  # segmentation and depth from one flat pass
    ],
)
def test_render_passes(scene, monkeypatch, preset, request_, passes):
    model, data = scene
    cam = MujocoCamera(model, "down", 24, 32, preset=preset)
    try:
        cam.render(data)  # make the GL context outside the count
        calls = _count_gl_calls(monkeypatch)
        images = cam.render(data, **request_)
    finally:
        cam.close()
    assert calls == {"render": passes, "read": passes}
    wanted = {"rgb", "depth", "segmentation"} - {k for k, v in request_.items() if not v}
    assert set(images) == wanted
    for name, image in images.items():
        assert image.shape[:2] == (24, 32) and image.flags["C_CONTIGUOUS"], name


def test_fast_preset_is_single_sample_and_leaves_the_model_as_it_was(scene):
    model, data = scene
    assert model.vis.quality.offsamples == 4  # MuJoCo's default
    box = model.body("box").id
    blended = {}
    for preset in RENDER_PRESETS:
        cam = MujocoCamera(model, "down", 60, 80, preset=preset)
        try:
            images = cam.render(data)
        finally:
            cam.close()
        assert model.vis.quality.offsamples == 4
        rgb = images["rgb"].astype(int)
        # a grey floor pixel has r == g == b; a red tint outside the box's mask is a blend of both
        outside = images["segmentation"] != box
        blended[preset] = int((rgb[..., 0] - rgb[..., 1] > 2)[outside].sum())
    # single-sample: no pixel mixes box and floor; 4x multisampling blends the silhouette
    assert blended["fast"] == 0 and blended["quality"] > 0, blended


def test_presets_picture_the_same_scene(scene):
    from _presets import PRESET_RGB_MAD_BOUND

    model, data = scene
    images = {}
    for preset in RENDER_PRESETS:
        cam = MujocoCamera(model, "side", 60, 80, preset=preset)
        try:
            images[preset] = cam.render(data)
        finally:
            cam.close()
    fast, quality = images["fast"], images["quality"]
    np.testing.assert_array_equal(fast["segmentation"], quality["segmentation"])
    np.testing.assert_allclose(fast["depth"], quality["depth"], atol=0.01 * 3)  # edges only
    scene_pixels = quality["segmentation"] >= 0
    mad = np.abs(fast["rgb"].astype(float) - quality["rgb"])[scene_pixels].mean()
    assert mad < PRESET_RGB_MAD_BOUND


_TRANSLUCENT = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <camera name="down" pos="0 0 2" fovy="45"/>
    <geom type="box" size=".5 .5 .1" rgba=".5 .5 .5 1"/>
    <geom type="box" pos="0 0 1" size=".05 .05 .05" rgba="0 1 0 .5"/>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize(
    "preset, segmentation, depth",
    [
        ("fast", False, 1.9),  # shaded pass: the translucent box writes no depth, the floor top is 1.9 m away
        ("fast", True, 0.95),  # flat pass: every drawn geom is opaque (the box's top, 0.95 m away)
        ("quality", False, 0.95),
        ("quality", True, 0.95),
    ],
)
def test_depth_of_translucent_geoms(preset, segmentation, depth):
    model = mujoco.MjModel.from_xml_string(_TRANSLUCENT)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = MujocoCamera(model, "down", 32, 32, preset=preset)
    try:
        images = cam.render(data, segmentation=segmentation)
    finally:
        cam.close()
    assert images["depth"][16, 16] == pytest.approx(depth, abs=1e-3)
