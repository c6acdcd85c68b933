"""The `learned` IRM backend: the network of irm_model/network.py behind the IrmBackend interface.

* Batched, CPU or CUDA (`device`), float32 by default (float64 for gradient checks).
* Differentiable with respect to the base pose: the base -> EE transform is written in torch,
  T_armbase_ee = (T_world_base(x, y, yaw) · T_base_armbase)⁻¹ · T_world_ee, so autograd gives the exact
  d score / d(x, y, yaw) of the network's score (what the MPC linearizes φ_IRM = 1 - score with).
  The transform runs in float64 (world coordinates far from the origin lose nothing), the net in `dtype`.
* score = P(reachable) · normalized score given reachable: smooth, 0 where unreachable, in [0, 1].

Weights file (safetensors): the net's tensors (float16 or float32) and text metadata:
`format` (= WEIGHTS_FORMAT), `version`, `robot_hash`, `net_config` (JSON), `train_config` (JSON),
`metrics` (JSON), and, from calibrated training on, `reach_threshold` (τ: the net says "reachable" where
P(reachable) > τ; chosen by irm_model.calibrate on IK pairs of their own seed) and `calibration` (JSON:
how τ was chosen and how well it does there). A file without `reach_threshold` (trained before
calibration) still loads, with τ = DEFAULT_REACH_THRESHOLD = 0.5 (`WeightsInfo.threshold_calibrated`
False). `load_weights` refuses, with an IrmError saying what is wrong, a file that is missing,
not safetensors, of another format or version, for another robot, or with non-finite weights.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from irm_model.backend import BaseGrid, IrmBackend, check_pairs, register
from irm_model.errors import IrmError
from irm_model.network import IrmNet, NetConfig
from sim.robot import Robot, load_robot
from sim.robot.files import DEFAULT_ROBOT

WEIGHTS_FORMAT = "irmpc.irm-net"
WEIGHTS_VERSION = "1"
DEFAULT_WEIGHTS_PATH = Path(__file__).resolve().parents[1] / "artifacts" / "irm" / "learned.safetensors"
"""Where `irmpc irm train` writes the weights and the backend looks for them (next to the grid's map)."""


def default_weights_path(robot: Robot | None = None) -> Path:
    """DEFAULT_WEIGHTS_PATH for the Panda-Scout (the default robot), learned-<name>.safetensors beside it
    for the others (as irm_model.grid.default_map_path)."""
    if robot is None or robot.name == DEFAULT_ROBOT:
        return DEFAULT_WEIGHTS_PATH
    return DEFAULT_WEIGHTS_PATH.with_name(f"learned-{robot.name}.safetensors")


SLICE_CHUNK = 65536  # poses per forward pass when slicing
DEFAULT_REACH_THRESHOLD = 0.5
"""The verdict threshold of weights (or a net in memory) that carry no calibrated one."""


def check_threshold(tau: object, where: str = "reach_threshold") -> float:
    """τ as a float in (0, 1), or IrmError."""
    try:
        t = float(tau)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise IrmError(f"{where} {tau!r} is not a number") from None
    if not 0.0 < t < 1.0:
        raise IrmError(f"{where} {t} must lie in (0, 1)")
    return t


@dataclass(frozen=True)
class WeightsInfo:
    """What a weights file says about itself."""

    path: str
    robot_hash: str
    net_config: NetConfig
    version: str = WEIGHTS_VERSION
    train_config: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    file_bytes: int = 0
    reach_threshold: float = DEFAULT_REACH_THRESHOLD  # τ: "reachable" where P(reachable) > τ
    threshold_calibrated: bool = False  # False: the file holds no τ (trained before calibration): 0.5
    calibration: dict = field(default_factory=dict)  # how τ was chosen (irm_model.calibrate)
    robot_name: str = ""  # the robot trained for (sim.robot.Robot.name); "" in files from before robot files


def save_weights(
    net: IrmNet,
    path: str | os.PathLike,
    *,
    robot_hash: str,
    train_config: dict | None = None,
    metrics: dict | None = None,
    dtype: torch.dtype = torch.float16,
    reach_threshold: float | None = None,
    calibration: dict | None = None,
    robot_name: str | None = None,
) -> int:
    """Write the net's weights with their metadata (atomically: temp file, then rename); returns bytes.

    `reach_threshold` (τ) is stored when given; without it the file reads back with τ = 0.5, uncalibrated.
    """
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", dtype).contiguous() for k, v in net.state_dict().items()}
    meta = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "robot_hash": robot_hash,
        "net_config": json.dumps(net.config.to_dict()),
        "train_config": json.dumps(train_config or {}, sort_keys=True, default=str),
        "metrics": json.dumps(metrics or {}, sort_keys=True),
    }
    if robot_name:
        meta["robot"] = robot_name
    if reach_threshold is not None:
        meta["reach_threshold"] = repr(check_threshold(reach_threshold))
        meta["calibration"] = json.dumps(calibration or {}, sort_keys=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path.stat().st_size


def read_info(path: str | os.PathLike) -> WeightsInfo:
    """The metadata of a weights file, checked for format and version (IrmError otherwise)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise IrmError(f"learned IRM weights {path} not found (train them with `irmpc irm train`)")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises SafetensorError / OSError on a corrupt header
        raise IrmError(f"learned IRM weights {path} are corrupt (not a safetensors file): {exc}") from None
    if meta.get("format") != WEIGHTS_FORMAT:
        raise IrmError(
            f"{path} is not an IRM network (format {meta.get('format')!r}, want {WEIGHTS_FORMAT!r})"
        )
    if meta.get("version") != WEIGHTS_VERSION:
        raise IrmError(
            f"{path} has weights version {meta.get('version')!r}; this code reads {WEIGHTS_VERSION!r}"
        )
    try:
        net_config = NetConfig.from_dict(json.loads(meta["net_config"]))
        train_config = json.loads(meta.get("train_config", "{}"))
        metrics = json.loads(meta.get("metrics", "{}"))
        calibration = json.loads(meta.get("calibration", "{}"))
    except (KeyError, ValueError, TypeError) as exc:
        raise IrmError(f"{path}: bad metadata ({type(exc).__name__}: {exc})") from None
    calibrated = "reach_threshold" in meta
    tau = (
        check_threshold(meta["reach_threshold"], f"{path}: reach_threshold")
        if calibrated
        else DEFAULT_REACH_THRESHOLD
    )
    return WeightsInfo(
        path=str(path),
        robot_hash=meta.get("robot_hash", ""),
        net_config=net_config,
        version=meta["version"],
        train_config=train_config,
        metrics=metrics,
        file_bytes=path.stat().st_size,
        reach_threshold=tau,
        threshold_calibrated=calibrated,
        calibration=calibration,
        robot_name=meta.get("robot", ""),
    )


def load_weights(
    path: str | os.PathLike,
    *,
    robot_hash: str | None = None,
    device: str | torch.device = "cpu",
    robot: Robot | None = None,
) -> tuple[IrmNet, WeightsInfo]:
    """The network (float32, eval mode, on `device`) and its metadata.

    Raises IrmError when the file is missing or corrupt, of another format or version, built for another
    robot (when `robot_hash` or `robot` is given: the message names both robots), or holds non-finite
    weights.
    """
    from safetensors.torch import load_file

    if robot is not None and not Path(path).is_file():  # the command that makes them, for this robot
        raise IrmError(
            f"learned IRM weights {path} not found (train them with `irmpc irm train --robot {robot.name}`)"
        )
    info = read_info(path)
    if robot is not None:
        robot_hash = robot_hash or robot.model_hash
    if robot_hash is not None and info.robot_hash != robot_hash:
        trained = f"{info.robot_hash!r} ({info.robot_name or 'robot of unrecorded name'})"
        asked = f"{robot_hash!r}" + (f" ({robot.name})" if robot is not None else "")
        retrain = f" --robot {robot.name}" if robot is not None else ""
        raise IrmError(
            f"learned IRM weights {path} are for robot model {trained}, this robot is {asked}; "
            f"retrain with `irmpc irm train{retrain}`"
        )
    try:
        tensors = load_file(str(path), device="cpu")
    except Exception as exc:
        raise IrmError(f"learned IRM weights {path} are corrupt: {exc}") from None
    net = IrmNet(info.net_config)
    try:
        net.load_state_dict({k: v.float() for k, v in tensors.items()})
    except RuntimeError as exc:
        raise IrmError(f"learned IRM weights {path} do not fit their net_config: {exc}") from None
    bad = [k for k, v in net.state_dict().items() if not torch.isfinite(v).all()]
    if bad:
        raise IrmError(f"learned IRM weights {path} hold non-finite values (in {', '.join(bad)})")
    return net.to(device).eval(), info


def armbase_pose(
    T_world_ee: torch.Tensor, base_xy_yaw: torch.Tensor, T_base_armbase: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(R_armbase_ee (K,3,3), p_armbase_ee (K,3) [m]) of K (EE pose in world, base pose) pairs, in torch.

    Same maths as irm_model.backend.T_armbase_ee: R_ae = R_baᵀ Rz(-yaw) R_we,
    p_ae = R_baᵀ (Rz(-yaw) (p_we - (x, y, 0)) - p_ba). Differentiable with respect to both inputs.
    """
    R_ae, p_ae, _, _ = _armbase_pose_and_tangents(T_world_ee, base_xy_yaw, T_base_armbase, tangents=False)
    return R_ae, p_ae


def _armbase_pose_and_tangents(
    T_world_ee: torch.Tensor, base_xy_yaw: torch.Tensor, T_base_armbase: torch.Tensor, tangents: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """R_ae (K,3,3), p_ae (K,3) and, with `tangents`, their derivatives with respect to the base pose:
    dR_ae/dyaw (K,3,3) (R_ae does not depend on x, y) and dp_ae/d(x, y, yaw) (K,3,3), column j = d/d base_j.
    """
    K = base_xy_yaw.shape[0]
    c, s = torch.cos(base_xy_yaw[:, 2]), torch.sin(base_xy_yaw[:, 2])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    Rz_t = torch.stack((c, s, zero, -s, c, zero, zero, zero, one), 1).view(K, 3, 3)  # Rz(-yaw)
    R_ba_t = T_base_armbase[:3, :3].T
    d = T_world_ee[:, :3, 3] - torch.stack((base_xy_yaw[:, 0], base_xy_yaw[:, 1], zero), 1)  # (K, 3)
    A = R_ba_t @ Rz_t  # (K, 3, 3): world -> arm-base rotation
    R_ae = A @ T_world_ee[:, :3, :3]
    p_ae = (A @ d[:, :, None])[:, :, 0] - R_ba_t @ T_base_armbase[:3, 3]
    if not tangents:
        return R_ae, p_ae, None, None
    dRz_t = torch.stack((-s, c, zero, -c, -s, zero, zero, zero, zero), 1).view(K, 3, 3)  # d Rz(-yaw)/d yaw
    dA = R_ba_t @ dRz_t
    dR_dyaw = dA @ T_world_ee[:, :3, :3]
    dp = torch.cat((-A[:, :, :2], (dA @ d[:, :, None])), 2)  # (K, 3, 3): d p_ae / d (x, y, yaw)
    return R_ae, p_ae, dR_dyaw, dp


@register("learned")
class LearnedBackend(IrmBackend):
    """The network as an IRM backend.

    Args:
        weights: a weights file (default DEFAULT_WEIGHTS_PATH) or an IrmNet in memory.
        robot: the robot (default: the packaged one); weights for another model hash are refused.
        device: "cpu", "cuda", "cuda:1", ...
        dtype: the net's dtype (float32; float64 for finite-difference checks).
        reach_threshold: τ of the verdict `says_reachable` (P(reachable) > τ); default: the weights
            file's (0.5 for a file without one, and for a net in memory).

    The score (P · s, what the MPC and the slices use) does not depend on τ.
    """

    name = "learned"

    def __init__(
        self,
        weights: str | os.PathLike | IrmNet | None = None,
        robot: Robot | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        reach_threshold: float | None = None,
    ) -> None:
        self.robot = robot or load_robot()
        self.robot_hash = self.robot.model_hash
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise IrmError("--device cuda asked for, but torch sees no CUDA device; valid here: cpu")
        self.dtype = dtype
        if isinstance(weights, IrmNet):
            net, self.info = (
                weights,
                WeightsInfo(path="", robot_hash=self.robot_hash, net_config=weights.config),
            )
        else:
            net, self.info = load_weights(
                weights if weights is not None else default_weights_path(self.robot), robot=self.robot
            )
        self.threshold_given = reach_threshold is not None  # True: τ overrides the file's
        self.reach_threshold = (
            check_threshold(reach_threshold) if reach_threshold is not None else self.info.reach_threshold
        )
        self.net = net.to(self.device, dtype).eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._T_ba = torch.as_tensor(self.robot.T_base_armbase, dtype=torch.float64, device=self.device)

    @classmethod
    def from_file(
        cls, path: str | os.PathLike | None = None, robot: Robot | None = None, **options: object
    ) -> LearnedBackend:
        """Load a weights file (default DEFAULT_WEIGHTS_PATH); `options`: device, dtype, reach_threshold."""
        return cls(path, robot=robot, **options)  # type: ignore[arg-type]

    # --- core evaluation -------------------------------------------------------------------------
    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64, device=self.device)

    def _score_t(self, T_world_ee: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        R, p = armbase_pose(T_world_ee, base, self._T_ba)
        reach, score = self.net.predict(R.to(self.dtype), p.to(self.dtype))
        return reach * score

    def reach_and_score(
        self, R_armbase_ee: np.ndarray, p_armbase_ee_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The two heads for EE poses in the arm-base frame: P(reachable) (B,), normalized score (B,)."""
        out_p, out_s = [], []
        with torch.inference_mode():
            for i in range(0, len(p_armbase_ee_m), SLICE_CHUNK):
                R = torch.as_tensor(R_armbase_ee[i : i + SLICE_CHUNK], dtype=self.dtype, device=self.device)
                p = torch.as_tensor(p_armbase_ee_m[i : i + SLICE_CHUNK], dtype=self.dtype, device=self.device)
                a, b = self.net.predict(R, p)
                out_p.append(a.double().cpu().numpy())
                out_s.append(b.double().cpu().numpy())
        if not out_p:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(out_p), np.concatenate(out_s)

    def reach_probability(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        """(K,) P(reachable) of K (EE pose, base pose) pairs (the net says "reachable" where > τ)."""
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        out = []
        with torch.inference_mode():
            for i in range(0, len(b), SLICE_CHUNK):
                R, p = armbase_pose(
                    self._tensor(T[i : i + SLICE_CHUNK]), self._tensor(b[i : i + SLICE_CHUNK]), self._T_ba
                )
                out.append(self.net.predict(R.to(self.dtype), p.to(self.dtype))[0])
        return torch.cat(out).double().cpu().numpy() if out else np.zeros(0)

    def says_reachable(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        """(K,) bool: the net's verdict, P(reachable) > reach_threshold (τ)."""
        return self.reach_probability(T_world_ee, base_xy_yaw) > self.reach_threshold

    # --- IrmBackend ------------------------------------------------------------------------------
    def score(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        out = []
        with torch.inference_mode():
            for i in range(0, len(b), SLICE_CHUNK):
                out.append(
                    self._score_t(self._tensor(T[i : i + SLICE_CHUNK]), self._tensor(b[i : i + SLICE_CHUNK]))
                )
        if not out:
            return np.zeros(0)
        return torch.cat(out).double().cpu().numpy()

    def score_and_grad(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Scores (K,) and exact gradients (K, 3) d score / d(x m, y m, yaw rad) of the base pose.

        Chain rule: autograd gives d score / d(R_ae, p_ae) through the net; the base -> arm-base transform's
        derivatives are analytic (cheaper than taping it: this is the MPC's per-iteration call).
        """
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        with torch.no_grad():
            R, p, dR_dyaw, dp = _armbase_pose_and_tangents(self._tensor(T), self._tensor(b), self._T_ba)
        R_in = R.to(self.dtype).requires_grad_(True)
        p_in = p.to(self.dtype).requires_grad_(True)
        with torch.enable_grad():
            reach, norm = self.net.predict(R_in, p_in)
            score = reach * norm  # (K,); row k depends on pose k only
            gR, gp = torch.autograd.grad(score.sum(), (R_in, p_in))
        gR, gp = gR.double(), gp.double()
        grad = (gp[:, :, None] * dp).sum(1)  # (K, 3)
        grad[:, 2] += (gR * dR_dyaw).sum((1, 2))
        return score.detach().double().cpu().numpy(), grad.cpu().numpy()

    def slice(self, T_world_ee: np.ndarray, grid: BaseGrid) -> np.ndarray:
        T = np.asarray(T_world_ee, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            raise IrmError("EE pose must be finite (got NaN or inf)")
        poses = self._tensor(grid.poses())
        T_t = self._tensor(T)[None]
        out = []
        with torch.inference_mode():
            for part in torch.split(poses, SLICE_CHUNK):
                out.append(self._score_t(T_t.expand(len(part), 4, 4), part))
        return torch.cat(out).double().cpu().numpy().reshape(grid.nx, grid.ny, grid.nyaw)

    def file_bytes(self) -> int:
        """Size of the weights file this backend loaded (0 when built from a net in memory)."""
        return int(self.info.file_bytes)
