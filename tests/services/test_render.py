"""Fig. 3's renders (services/experiments/render.py) draw the Panda with its real meshes: the render model
is the sim's model plus visual-only mesh geoms (same joints, bodies, masses and poses at any qpos), the
sim's model is untouched, the frames differ from the shapes' frames, and without the meshes the frames are
the shapes' and a warning says so once.

The kinematic checks build a stand-in display directory (one small box .obj per link) so that they run
without `make meshes`; the frame checks with the real meshes skip when they are not built."""

import json

import mujoco
import numpy as np
import pytest

from services.display_robot import default_dir, load_description, obj_meshes
from services.experiments import render
from sim.scenario import SCENARIOS, load_scenario

SCENARIO = "linear"
PANDA_LINKS = [f"panda_link{i}" for i in range(8)]

needs_obj_meshes = pytest.mark.skipif(
    set(obj_meshes(load_description(), default_dir())) != set(PANDA_LINKS),
    reason=f"no built Panda .obj meshes in {default_dir()} (make meshes)",
)

BOX_OBJ = "".join(f"v {x} {y} {z}\n" for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (0.0, 0.1)) + (
    "f 1 3 4 2\nf 5 6 8 7\nf 1 2 6 5\nf 3 7 8 4\nf 1 5 7 3\nf 2 4 8 6\n"
)


@pytest.fixture
def box_display(tmp_path):
    """A display directory with two box-shaped .obj parts per link (two colours), as the build lists them."""
    desc = load_description()
    links = {}
    for name in desc.links:
        objs = []
        for k, rgba in enumerate(([1.0, 1.0, 1.0, 1.0], [0.25, 0.25, 0.25, 1.0])):
            (tmp_path / f"{name}.{k}.obj").write_text(BOX_OBJ)
            objs.append({"file": f"{name}.{k}.obj", "rgba": rgba})
        links[name] = {"from": desc.links[name].mesh, "obj": objs}
    (tmp_path / "manifest.json").write_text(json.dumps({"source": desc.source, "links": links}))
    return tmp_path


def _random_qpos(model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    qpos = rng.uniform(-2.0, 2.0, model.nq)
    limited = model.jnt_limited.astype(bool)
    adr = model.jnt_qposadr[limited]
    qpos[adr] = rng.uniform(model.jnt_range[limited, 0], model.jnt_range[limited, 1])
    return qpos


def _assert_same_kinematics(sim: mujoco.MjModel, drawn: mujoco.MjModel) -> None:
    assert (drawn.nq, drawn.nv, drawn.nu, drawn.nbody, drawn.njnt, drawn.nsite) == (
        sim.nq,
        sim.nv,
        sim.nu,
        sim.nbody,
        sim.njnt,
        sim.nsite,
    )
    assert [drawn.body(i).name for i in range(drawn.nbody)] == [sim.body(i).name for i in range(sim.nbody)]
    assert [drawn.joint(i).name for i in range(drawn.njnt)] == [sim.joint(i).name for i in range(sim.njnt)]
    for field in ("body_mass", "body_inertia", "body_ipos", "body_pos", "body_quat", "qpos0", "jnt_range"):
        assert np.array_equal(getattr(drawn, field), getattr(sim, field)), field
    d_sim, d_drawn = mujoco.MjData(sim), mujoco.MjData(drawn)
    rng = np.random.default_rng(0)
    for _ in range(50):
        qpos = _random_qpos(sim, rng)
        d_sim.qpos[:] = d_drawn.qpos[:] = qpos
        mujoco.mj_kinematics(sim, d_sim)
        mujoco.mj_kinematics(drawn, d_drawn)
        for field in ("xpos", "xquat", "xmat", "xipos", "site_xpos"):
            assert np.allclose(getattr(d_drawn, field), getattr(d_sim, field), rtol=0, atol=1e-12), field


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_render_model_has_the_sims_kinematics_and_the_meshes_on_the_panda_links(box_display, scenario):
    sim = load_scenario(scenario).build_model()
    drawn, geometry = render.render_model(scenario, box_display)
    assert geometry == "meshes"
    _assert_same_kinematics(sim, drawn)
    desc = load_description()
    assert drawn.nmesh == 2 * len(desc.links) and drawn.ngeom == sim.ngeom + drawn.nmesh
    for g in range(drawn.ngeom):
        body = drawn.body(drawn.geom_bodyid[g]).name
        if drawn.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            assert body in desc.links, body
            assert (drawn.geom_contype[g], drawn.geom_conaffinity[g]) == (0, 0)
            assert drawn.geom_group[g] == render.MESH_GROUP
        elif body in desc.links:  # the link's own shape: hidden in the render
            assert drawn.geom_group[g] == render.HIDDEN_GROUP
        else:  # the base and the obstacles, shown as in the sim's model
            assert drawn.geom_group[g] == 0


def test_each_mesh_sits_on_its_link_at_the_visual_origin(box_display, monkeypatch):
    """The .obj's corners where the link's frame and the visual origin put them (MuJoCo recentres a mesh
    at its centroid and offsets the geom), with visual origins that are not the identity (the Panda's
    all are)."""
    import dataclasses

    import services.display_robot as display_robot

    real = display_robot.load_description()
    rng = np.random.default_rng(2)
    links = {
        name: dataclasses.replace(v, xyz=tuple(rng.uniform(-0.05, 0.05, 3)), rpy=tuple(rng.uniform(-1, 1, 3)))
        for name, v in real.links.items()
    }
    desc = dataclasses.replace(real, links=links)
    monkeypatch.setattr(display_robot, "load_description", lambda path=None: desc)
    drawn, geometry = render.render_model(SCENARIO, box_display)
    assert geometry == "meshes"
    d = mujoco.MjData(drawn)
    d.qpos[:] = _random_qpos(drawn, np.random.default_rng(1))
    mujoco.mj_kinematics(drawn, d)
    corners = np.array(
        [[float(v) for v in line.split()[1:]] for line in BOX_OBJ.splitlines() if line[0] == "v"]
    )
    meshes = np.flatnonzero(drawn.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    assert len(meshes) == 2 * len(links)
    for g in meshes:
        b = drawn.geom_bodyid[g]
        T_link_visual = links[drawn.body(b).name].T_link_visual
        want = (
            d.xmat[b].reshape(3, 3) @ (T_link_visual[:3, :3] @ corners.T + T_link_visual[:3, 3:4])
        ).T + d.xpos[b]
        m = drawn.geom_dataid[g]
        verts = drawn.mesh_vert[drawn.mesh_vertadr[m] : drawn.mesh_vertadr[m] + drawn.mesh_vertnum[m]]
        got = (d.geom_xmat[g].reshape(3, 3) @ verts.T).T + d.geom_xpos[g]
        assert np.allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-9), drawn.body(b).name


@needs_obj_meshes
def test_the_render_model_with_the_built_meshes_has_the_sims_kinematics():
    sim = load_scenario(SCENARIO).build_model()
    drawn, geometry = render.render_model(SCENARIO)
    assert geometry == "meshes"
    _assert_same_kinematics(sim, drawn)
    assert drawn.nmesh == sum(len(p) for p in obj_meshes(load_description(), default_dir()).values())


def test_building_the_render_model_leaves_the_sims_model_as_it_was(box_display):
    before = load_scenario(SCENARIO).build_model()
    render.render_model(SCENARIO, box_display)
    after = load_scenario(SCENARIO).build_model()
    assert (after.ngeom, after.nmesh) == (before.ngeom, 0)
    for field in ("geom_group", "geom_rgba", "geom_contype", "geom_conaffinity", "body_mass"):
        assert np.array_equal(getattr(after, field), getattr(before, field)), field


def test_without_meshes_the_render_model_is_the_sims(tmp_path, caplog):
    sim = load_scenario(SCENARIO).build_model()
    with caplog.at_level("WARNING", logger="irmpc.render"):
        drawn, geometry = render.render_model(SCENARIO, tmp_path / "none")
        render.render_model(SCENARIO, tmp_path / "none")
    assert geometry == "shapes"
    said = [r.getMessage() for r in caplog.records if "Panda .obj meshes" in r.getMessage()]
    assert len(said) == 1 and "make meshes" in said[0], said
    _assert_same_kinematics(sim, drawn)
    assert (drawn.ngeom, drawn.nmesh) == (sim.ngeom, 0)
    assert np.array_equal(drawn.geom_group, sim.geom_group)
    assert render.render_model(SCENARIO, None)[1] == "shapes"


def _qpos_at_start() -> list[np.ndarray]:
    sc = load_scenario(SCENARIO)
    q = sc.q_start.copy()
    q2 = q + np.array([0.4, -0.3, 0.2, 0.3, -0.2, 0.4, 0.5])
    return [np.concatenate([sc.base_start, q]), np.concatenate([sc.base_start + [0.3, 0.1, 0.2], q2])]


@needs_obj_meshes
def test_mesh_frames_are_not_blank_and_differ_from_the_shapes():
    qpos = _qpos_at_start()
    meshes = render.render_frames(SCENARIO, qpos)
    shapes = render.render_frames(SCENARIO, qpos, display_dir=None)
    for mesh, shape in zip(meshes, shapes, strict=True):
        assert mesh.shape == (render.FRAME_H, render.FRAME_W, 3) and mesh.dtype == np.uint8
        assert mesh.astype(float).var() > 50.0  # a scene, not a flat colour
        diff = np.abs(mesh.astype(float) - shape)
        assert diff.mean() > 0.5, diff.mean()  # the arm is drawn otherwise
        assert (diff.max(axis=2) > 40).mean() > 0.005  # on a good part of the frame (the arm's outline)


def test_without_meshes_the_frames_are_the_shapes_and_it_is_said_once(tmp_path, caplog):
    qpos = _qpos_at_start()[:1]
    with caplog.at_level("WARNING", logger="irmpc.render"):
        missing = render.render_frames(SCENARIO, qpos, display_dir=tmp_path / "none")
        render.render_frames(SCENARIO, qpos, display_dir=tmp_path / "none")
    said = [r.getMessage() for r in caplog.records if "Panda .obj meshes" in r.getMessage()]
    assert len(said) == 1 and "make meshes" in said[0], said
    shapes = render.render_frames(SCENARIO, qpos, display_dir=None)
    assert np.array_equal(missing[0], shapes[0])
    assert missing[0].astype(float).var() > 50.0
