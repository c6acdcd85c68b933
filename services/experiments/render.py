"""The paper's Fig. 3: the whole-body configuration of each planner at the same instants, side by side,
rendered by MuJoCo offscreen (no display: `MUJOCO_GL=egl` through Mesa's llvmpipe on a CPU machine;
osmesa works too with Debian's libosmesa6). MuJoCo picks its GL platform when it is first imported, so
`render_frames` renders in a child process (`python -m services.experiments.render IN OUT`) started with
MUJOCO_GL=egl unless the caller's environment names another platform.

Each frame is the scenario's model (the same scene the sim steps) put into the recorded qpos of a run and
seen by a free camera that looks at the robot from the side and a little above, the same camera for every
planner at a given instant; the EE reference path is the scenario's own geometry where it has one.

The Panda is drawn with its real meshes when they are built (`make meshes`: franka_description's, as
.obj files per link and colour, services/display_robot): `render_model` adds them to a copy of the
scenario's MjSpec as visual-only mesh geoms (contype = conaffinity = 0, density 0, group 1) at each
link's visual origin from panda_scout.json, and moves the links' own shapes (their collision cylinders,
which are all the sim's model has) to group 3, which the renderer hides. Only geoms are added, and the
links have explicit inertials: the compiled model has the sim's joints, bodies, masses and poses (a test
checks forward kinematics), and the model the sim steps is never touched. Without the meshes the frames
are the shapes, as before, and that is said once (a warning on the `irmpc.render` logger).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import mujoco
import numpy as np

from services.errors import ServicesError
from sim.scenario import load_scenario

FRAME_W, FRAME_H = 320, 240
DEFAULT_DISPLAY: Path = Path("<default display dir>")  # sentinel: services.display_robot.default_dir()
HIDDEN_GROUP = 3  # the links' own shapes in a meshes render: mjvOption shows groups 0-2 by default
MESH_GROUP = 1

log = logging.getLogger("irmpc.render")
_said: set[str] = set()  # the display directories whose missing meshes were already reported


def panda_meshes(display_dir: Path | None = DEFAULT_DISPLAY) -> dict | None:
    """The Panda links' .obj parts in `display_dir` (services.display_robot.obj_meshes), or None when
    not asked for (display_dir None) or not all built, which is said once per directory."""
    if display_dir is None:
        return None
    from services.display_robot import default_dir, load_description, obj_meshes

    display_dir = default_dir() if display_dir == DEFAULT_DISPLAY else Path(display_dir)
    desc = load_description()
    parts = obj_meshes(desc, display_dir)
    missing = [name for name in desc.links if name not in parts]
    if not missing:
        return parts
    if str(display_dir) not in _said:
        _said.add(str(display_dir))
        log.warning(
            "no Panda .obj meshes for %s in %s (`make meshes` builds them): rendering the robot with "
            "the model's shapes",
            ", ".join(missing),
            display_dir,
        )
    return None


def render_spec(scenario: str, display_dir: Path | None = DEFAULT_DISPLAY) -> tuple[mujoco.MjSpec, str]:
    """The MjSpec the frames are drawn from and how it draws the Panda ("meshes" or "shapes"): the
    scenario's spec (a fresh copy: the sim's is never touched) with the Panda meshes added when built."""
    from services.display_robot import load_description

    spec = load_scenario(scenario).build_spec()
    parts = panda_meshes(display_dir)
    if parts is None:
        return spec, "shapes"
    # the visual meshes have contype = conaffinity = 0, which the URDF's discardvisual would drop; keep
    # them, and drop by hand what it drops from the sim's model (the floor), so the scene stays the sim's
    for body in spec.bodies:
        for geom in list(body.geoms):
            if geom.contype == 0 and geom.conaffinity == 0:
                spec.delete(geom)
    spec.compiler.discardvisual = False
    for link, visual in load_description().links.items():
        body = spec.body(link)
        for geom in body.geoms:
            geom.group = HIDDEN_GROUP
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(visual.T_link_visual[:3, :3]).ravel())
        for k, part in enumerate(parts[link]):
            name = f"{link}_visual_{k}"
            spec.add_mesh(name=name, file=str(part.path.resolve()))
            body.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=name,
                pos=list(visual.xyz),
                quat=quat.tolist(),
                rgba=list(part.rgba),
                contype=0,
                conaffinity=0,
                density=0.0,
                group=MESH_GROUP,
            )
    return spec, "meshes"


def render_model(scenario: str, display_dir: Path | None = DEFAULT_DISPLAY) -> tuple[mujoco.MjModel, str]:
    """`render_spec` compiled, with the headlight the frames are lit by."""
    spec, geometry = render_spec(scenario, display_dir)
    model = spec.compile()
    # the scene has no lights of its own: a bright headlight, so that the links read against the floor
    model.vis.headlight.ambient[:] = (0.45, 0.45, 0.45)
    model.vis.headlight.diffuse[:] = (0.7, 0.7, 0.7)
    return model, geometry


def render_configurations(
    scenario: str,
    qpos_by_instant: list[np.ndarray],
    width: int = FRAME_W,
    height: int = FRAME_H,
    display_dir: Path | None = DEFAULT_DISPLAY,
) -> list[np.ndarray]:
    """RGB frames (height, width, 3) uint8 of the scenario's model at each qpos (the sim's MuJoCo qpos),
    the Panda drawn with the meshes in `display_dir` when built (None: with the model's shapes)."""
    model, _ = render_model(scenario, display_dir)
    data = mujoco.MjData(model)
    frames = []
    with mujoco.Renderer(model, height, width) as renderer:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        for qpos in qpos_by_instant:
            qpos = np.asarray(qpos, dtype=np.float64)
            if qpos.shape != (model.nq,):
                raise ValueError(f"qpos needs {model.nq} values for {scenario!r}, got {qpos.shape}")
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            # look at the robot (base x, y; the arm's height), from its side and above
            cam.lookat[:] = (qpos[0], qpos[1], 0.6)
            cam.distance, cam.azimuth, cam.elevation = 3.2, 135.0, -25.0
            renderer.update_scene(data, camera=cam)
            frames.append(renderer.render().copy())
    return frames


def render_frames(
    scenario: str, qpos_by_instant: list[np.ndarray], display_dir: Path | None = DEFAULT_DISPLAY
) -> list[np.ndarray]:
    """render_configurations in a child process with an offscreen GL platform (see the module docstring).
    Whether the meshes are there is checked here, so that a warning reaches the caller's log."""
    if panda_meshes(display_dir) is None:
        display_dir = None  # said here (once); the child draws the shapes
    elif display_dir == DEFAULT_DISPLAY:
        from services.display_robot import default_dir

        display_dir = default_dir()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL") or "egl"}
    env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"] if env["MUJOCO_GL"] in ("egl", "osmesa") else "")
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "qpos.npz", Path(tmp) / "frames.npz"
        np.savez(
            src,
            scenario=np.array(scenario),
            qpos=np.asarray(qpos_by_instant, dtype=np.float64),
            display_dir=np.array("" if display_dir is None else str(Path(display_dir).resolve())),
        )
        res = subprocess.run(
            [sys.executable, "-m", "services.experiments.render", str(src), str(dst)],
            env=env,
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parents[2],
        )
        if res.returncode != 0:
            raise ServicesError(
                f"offscreen rendering failed (MUJOCO_GL={env['MUJOCO_GL']}; on Debian it needs libegl1 "
                f"libegl-mesa0 libgl1-mesa-dri, `make debs`): {res.stderr.strip()[-800:]}"
            )
        with np.load(dst) as f:
            return list(f["frames"])


def fig3(
    scenario: str,
    configurations: dict[str, dict[int, list[float]]],
    path: Path,
    tick_s: float = 1e-3,
    display_dir: Path | None = DEFAULT_DISPLAY,
) -> Path:
    """A grid of frames: one row per planner, one column per instant (the ticks every planner has); the
    Panda drawn with the meshes in `display_dir` when built (None: the model's shapes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planners = list(configurations)
    ticks = sorted(set.intersection(*(set(c) for c in configurations.values())))
    if not planners or not ticks:
        raise ValueError("fig3 needs at least one planner with configurations at common instants")
    fig, axes = plt.subplots(
        len(planners), len(ticks), figsize=(2.4 * len(ticks), 1.9 * len(planners)), squeeze=False
    )
    for i, p in enumerate(planners):
        frames = render_frames(scenario, [configurations[p][t] for t in ticks], display_dir)
        for j, (t, img) in enumerate(zip(ticks, frames, strict=True)):
            ax = axes[i][j]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"t = {t * tick_s:.1f} s", fontsize=9)
            if j == 0:
                ax.set_ylabel(p, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str]) -> int:
    """`python -m services.experiments.render IN.npz OUT.npz`: frames of IN's scenario and qpos rows (and
    its display_dir: the meshes', "" for the shapes)."""
    src, dst = argv
    with np.load(src) as f:
        scenario, qpos = str(f["scenario"]), f["qpos"]
        display = str(f["display_dir"]) if "display_dir" in f else ""
    frames = render_configurations(scenario, list(qpos), display_dir=Path(display) if display else None)
    np.savez(dst, frames=np.stack(frames))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
