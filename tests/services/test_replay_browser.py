"""Workflow 3 as a user sees it: a fresh run's run.rrd in Rerun's web viewer, in headless Chromium
(Debian's package, driven by Playwright with the system browser; `make test` installs both it and
tesseract). The checks are on the screenshot, taken once the data has loaded: the 3-D view shows the
base path and the EE reference in their colours, and the time panel reads sim_time (OCR). The camera
follows the robot over the whole run: with the time cursor moved back to the start (typed into the
time panel's field), the robot is drawn where it was at the end (before, the tracked entity held no
data and the view stood still while the base drove off).

IRMPC_SCREENSHOT=docs/replay.png keeps the screenshot (the README's), IRMPC_SCREENSHOT_START the one
at the start."""

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from services.procs import ROOT, free_port
from services.replay import COLORS

CHROMIUM = Path("/usr/bin/chromium")
TESSERACT = shutil.which("tesseract")
RERUN = Path(sys.executable).with_name("rerun")
VIEWPORT = {"width": 1280, "height": 720}
CHROMIUM_ARGS = [
    "--no-sandbox",  # as root (CI)
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=angle",  # WebGL on the CPU: Rerun's webgl renderer needs it
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
MIN_COLOURFUL = 3000  # of the 3-D view's ~0.44 Mpx; a 6 s linear run gives ~10 000
LOAD_TIMEOUT_S = 120.0  # the page needs ~25 s to load its data on a loaded 2-core machine
TIME_FIELD = (390, 585)  # the time panel's time field in VIEWPORT (the cursor's time, editable)
MIN_ROBOT = 500  # dark-grey pixels of the Scout's tyres and the Panda's dark parts; ~2400 drawn
FOLLOW_TOL_PX = 20  # robot's shift on screen between start and end; ~0 when followed, ~40+ when not

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.is_file(), reason="no /usr/bin/chromium (make test installs it)"),
    pytest.mark.skipif(TESSERACT is None, reason="no tesseract (make test installs it)"),
]


def colour_pixels(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 45) -> int:
    """Pixels of `rgb` (h, w, 3) within `tol` of `colour` in every channel."""
    return int((np.abs(rgb.astype(int) - np.array(colour)).max(axis=2) < tol).sum())


def colourful_pixels(rgb: np.ndarray) -> int:
    """Pixels with a clear hue (channels apart by > 60): an empty scene (gray grid on white) has none."""
    c = rgb.astype(int)
    return int(((c.max(axis=2) - c.min(axis=2)) > 60).sum())


def view3d(rgb: np.ndarray) -> np.ndarray:
    """The 3-D view's part of the screenshot: the left two thirds, below the top bar, above the time panel."""
    h, w, _ = rgb.shape
    return rgb[int(h * 0.06) : int(h * 0.8), : int(w * 0.64)]


def robot_pixels(rgb: np.ndarray) -> np.ndarray:
    """Mask of the dark neutral grey the robot is drawn in (tyres, the Panda's dark parts); nothing
    else in the scene is that dark and that grey."""
    c = rgb.astype(int)
    return (c.max(axis=2) < 90) & (c.max(axis=2) - c.min(axis=2) < 12)


def robot_on_screen(png: Path) -> tuple[int, np.ndarray]:
    """(pixels, centroid (x, y)) of the robot in the 3-D view, below its title bar."""
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB"))
    h, w, _ = rgb.shape
    mask = robot_pixels(rgb[int(h * 0.1) : int(h * 0.8), : int(w * 0.64)])
    ys, xs = np.nonzero(mask)
    return int(mask.sum()), np.array([xs.mean(), ys.mean()]) if xs.size else np.full(2, np.nan)


def seek(page: object, t_s: float) -> None:
    """Move the time cursor to `t_s` by typing it into the time panel's field."""
    page.mouse.dblclick(*TIME_FIELD)
    page.keyboard.press("Control+A")
    page.keyboard.type(f"{t_s:g}")
    page.keyboard.press("Enter")


def time_panel_text(png: Path) -> str:
    """OCR of the time panel's control row (left half of the strip below the views), enlarged 2x."""
    from PIL import Image

    im = Image.open(png).convert("L")
    w, h = im.size
    strip = im.crop((0, int(h * 0.75), w // 2, int(h * 0.95)))
    big = strip.resize((strip.width * 2, strip.height * 2))
    crop = png.with_name("time_panel.png")
    big.save(crop)
    res = subprocess.run([TESSERACT, str(crop), "-"], capture_output=True, text=True, timeout=60)
    return res.stdout


@pytest.fixture(scope="module")
def fresh_rrd(tmp_path_factory) -> Path:
    """run.rrd of a real 6 s `irmpc run` (irm-grid on a small map), written beside its run.mcap."""
    import math

    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid
    from irm_model.storage import save_grid
    from sim.robot import load_robot

    robot = load_robot()
    tmp = tmp_path_factory.mktemp("browser")
    cfg = BuildConfig(samples=300_000, seed=0, angle_res_rad=math.pi / 4, azimuth_bins=32, compile=False)
    save_grid(GridMap.from_build(build_grid(cfg, robot), robot.model_hash), tmp / "grid.npz")
    argv = [sys.executable, "-m", "services.cli", "run", "--scenario", "linear", "--planner", "irm-grid"]
    argv += ["--duration-s", "6", "--map", str(tmp / "grid.npz"), "--out", str(tmp / "runs")]
    env = {**os.environ, "IRMPC_SESSIONS": str(tmp / "sessions")}
    res = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    rrd = tmp / "runs" / "linear" / "irm-grid" / "run.rrd"
    assert rrd.stat().st_mtime >= rrd.with_name("run.mcap").stat().st_mtime
    return rrd


def test_the_web_viewer_shows_the_run_on_sim_time(fresh_rrd, tmp_path):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    web, grpc = free_port(), free_port()
    viewer = subprocess.Popen(
        [str(RERUN), str(fresh_rrd), "--web-viewer", "--renderer", "webgl", "--bind", "127.0.0.1"]
        + ["--web-viewer-port", str(web), "--port", str(grpc)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "BROWSER": "true"},  # rerun must not open a browser of its own
        start_new_session=True,  # the venv's `rerun` is a wrapper: its viewer child must go with it
    )
    url = f"http://127.0.0.1:{web}?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
    png, start_png = tmp_path / "replay.png", tmp_path / "replay_start.png"
    found: dict[str, int] = {}
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch_persistent_context(
                tempfile.mkdtemp(dir=tmp_path),  # a fresh profile every time
                executable_path=str(CHROMIUM),
                headless=True,
                viewport=VIEWPORT,
                args=CHROMIUM_ARGS,
            )
            page = browser.pages[0] if browser.pages else browser.new_page()
            end = time.monotonic() + LOAD_TIMEOUT_S
            while True:
                try:
                    page.goto(url, timeout=30_000)
                    break
                except Exception:  # noqa: BLE001 - the viewer's server is not up yet
                    assert viewer.poll() is None and time.monotonic() < end, (
                        "rerun's web viewer did not start"
                    )
                    time.sleep(1.0)
            while time.monotonic() < end:  # poll: the data arrives over ~25 s
                time.sleep(3.0)
                page.screenshot(path=str(png))
                rgb = view3d(np.asarray(Image.open(png).convert("RGB")))
                found = {
                    "colourful": colourful_pixels(rgb),  # the robot, the IRM heat map, the paths
                    "ee_reference": colour_pixels(rgb, COLORS["ee_reference"]),
                }
                if found["colourful"] > MIN_COLOURFUL and found["ee_reference"] > 0:
                    time.sleep(3.0)  # the panels settle
                    page.screenshot(path=str(png))
                    break
            seek(page, 0.0)  # back to the start (playback goes on, slowly on a software rasterizer)
            time.sleep(5.0)
            page.screenshot(path=str(start_png))
            browser.close()
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)  # the group: a terminated wrapper orphans the viewer
        try:
            viewer.wait(timeout=30)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(viewer.pid, signal.SIGKILL)
    for src, env in ((png, "IRMPC_SCREENSHOT"), (start_png, "IRMPC_SCREENSHOT_START")):
        if os.environ.get(env) and src.is_file():
            shutil.copyfile(src, os.environ[env])
    # the 3-D view is not empty: the robot and the heat map in colour, the EE reference in its green
    assert found.get("colourful", 0) > MIN_COLOURFUL and found.get("ee_reference", 0) > 0, found
    # the time panel is on sim time (the only timeline; before, log time was there too)
    text = time_panel_text(png)
    assert re.search(r"sim.?time", text), text
    assert re.search(r"\+\d+(\.\d+)?\s?s", text), text  # a sim-time position such as "+6.000s"
    # the camera follows the robot: at the start it is drawn where it is at the end
    start_text = time_panel_text(start_png)
    t_start = [float(x) for x in re.findall(r"\+(\d+\.\d+)\s?s", start_text)]
    assert t_start and min(t_start) < 2.0, start_text  # the cursor went back (the run is 6 s)
    (n_end, at_end), (n_start, at_start) = robot_on_screen(png), robot_on_screen(start_png)
    assert n_end > MIN_ROBOT and n_start > MIN_ROBOT, (n_end, n_start)
    shift = float(np.linalg.norm(at_end - at_start))
    assert shift < FOLLOW_TOL_PX, (shift, at_start, at_end)


def test_a_real_runs_rrd_draws_every_panda_link_with_its_mesh(fresh_rrd):
    """The run.rrd that `irmpc run` wrote (a real 6 s run): one static glTF Asset3D per Panda link, in
    that link's frame (when the meshes are built: `make test` builds them)."""
    from rerun.chunk import RrdReader

    from services.display_robot import default_dir, load_description, missing_meshes

    desc = load_description()
    if missing_meshes(desc, default_dir()):
        pytest.skip(f"no built Panda meshes in {default_dir()} (make meshes)")
    assets: dict[str, dict] = {}
    for chunk in RrdReader(fresh_rrd).stream().to_chunks():
        if "/visual_geometries/" in chunk.entity_path and chunk.is_static:
            batch = chunk.to_record_batch()
            row = assets.setdefault(chunk.entity_path, {})
            for name in batch.schema.names:
                row[name] = batch.column(name)[0].as_py()
    prefix = "/world/robot/panda_scout/visual_geometries"
    for link in desc.links:
        row = assets.get(f"{prefix}/{link}/visual_0", {})
        assert row.get("Asset3D:media_type") == ["model/gltf-binary"], (link, sorted(row))
        assert row.get("CoordinateFrame:frame") == [link], link
