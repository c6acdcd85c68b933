"""Training the learned IRM on a voxel map: seeded, with a progress bar, checkpoints and early stopping.

Loss per example: binary cross-entropy of the reachability logit against reachable / unreachable
(unreachable examples weighted `negative_weight`), plus
`score_weight` × the cross-entropy of the score logit against the voxel's normalized score (a soft
target in [0, 1]) on reachable examples only (the score head is the score *given* reachability).

Why weight the negatives: the map calls a voxel reachable when any sample fell in it, so at the boundary
it over-reaches by up to a voxel, and a pose it calls reachable there is often not (IK says so). Where
the net and the map disagree at the boundary, IK sides with "unreachable"; weighting the unreachable
examples moves the net's errors to that side, which keeps F1 against the map about the same and makes
the net agree with IK at least as often as the map does.

Schedule: AdamW, cosine decay of the learning rate from `lr` to `lr · min_lr_fraction` over the run's
progress = max(epoch fraction done, time-budget fraction used), so a run cut short by the time budget
still ends at a low learning rate. Early stopping on the validation loss (`patience` epochs without an
improvement of `min_delta`); the best epoch's weights are kept. A run is reproducible bit for bit for a
given seed and device when the time budget does not bind (`time_budget_s = 0` turns it off).

Calibration: after training, the decision threshold τ (the net says "reachable" where P > τ) is chosen
to agree best with IK on `calib_ik_n`-sized pairs of the eval's two protocols, drawn with a seed of their
own (irm_model.calibrate: 1 000 000 + the train seed; ~10-15 s on one CPU thread for the default
3000 pairs), on the net as the weights file stores it (float16 by default), among the τ whose F1 against
the map on the validation split is >= `calib_min_val_f1` (0.97; 0.5 always competes; 0 = no constraint). τ and the calibration's
figures go into the weights' metadata (`reach_threshold`, `calibration`) and `metrics["calibration"]`;
the test metrics are computed at τ (`at_half`: at 0.5). `calib_ik_n = 0`: no calibration, τ = 0.5.

Checkpoints (torch format) in `checkpoint_dir`: `last.pt` every epoch (model, optimizer, epoch, history,
the best weights so far: `resume=True` continues from it) and `best.pt` on each improvement. The final
weights go to a safetensors file with metadata (irm_model/learned.py).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from irm_model.calibrate import calibrate
from irm_model.dataset import DatasetConfig, VoxelDataset, VoxelMap, VoxelSamples, make_dataset
from irm_model.errors import IrmError
from irm_model.learned import LearnedBackend, save_weights
from irm_model.metrics import EVAL_BATCH, SampleTensors, evaluate_samples
from irm_model.network import IrmNet, NetConfig
from sim.robot import Robot, load_robot

CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings. Defaults: ~4-5 min on 2 CPU cores for the default dataset and net."""

    epochs: int = 40
    batch_size: int = 2048
    lr: float = 3e-3
    min_lr_fraction: float = 0.02
    weight_decay: float = 1e-5
    score_weight: float = 2.0
    negative_weight: float = 2.0  # weight of unreachable examples in the reachability loss (see below)
    patience: int = 6
    min_delta: float = 1e-4
    time_budget_s: float = 420.0  # stop (and decay the LR) by this wall time; 0 = no budget
    seed: int = 0
    device: str = "cpu"
    threads: int = 1  # torch intra-op threads (0: torch's default). 1: on a shared 2-core machine two
    # threads ran ~6x slower per epoch than one (43 s vs 7 s: intra-op threads spin against the other load)
    weights_dtype: str = "float16"  # how the weights file stores the tensors: float16 or float32
    calib_ik_n: int = 1000  # threshold calibration: 2n random base poses + n near the boundary; 0 = none
    calib_min_val_f1: float = 0.97  # only τ with validation F1 (vs the map) >= this compete; 0 = any τ
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise IrmError(f"epochs, batch_size must be >= 1 and lr > 0; got {self}")
        if self.calib_ik_n < 0 or not 0 <= self.calib_min_val_f1 <= 1:
            raise IrmError(
                f"calib_ik_n must be >= 0 (0: no calibration) and calib_min_val_f1 in [0, 1]; got "
                f"{self.calib_ik_n}, {self.calib_min_val_f1}"
            )
        if self.weights_dtype not in ("float16", "float32"):
            raise IrmError(f"weights_dtype {self.weights_dtype!r}; valid: float16, float32")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    net: IrmNet
    history: list[dict]
    best_epoch: int
    stopped: str  # "early_stop" | "max_epochs" | "time_budget"
    train_time_s: float
    metrics: (
        dict  # "test": the held-out voxel centres; "test_all_kinds": jittered poses too (evaluate_samples)
    )
    weights_path: str = ""
    file_bytes: int = 0
    dataset: dict = field(default_factory=dict)
    reach_threshold: float = 0.5  # τ (calibrated when config.calib_ik_n > 0)
    calibration: dict = field(default_factory=dict)  # irm_model.calibrate.calibrate's figures


def resolve_device(device: str) -> torch.device:
    """ "auto" -> cuda when available; "cuda" is refused with a clear message where there is none."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise IrmError(f"device {device!r} asked for but torch sees no CUDA device; valid here: cpu, auto")
    if dev.type not in ("cpu", "cuda"):
        raise IrmError(f"unsupported device {device!r}; valid: cpu, cuda[:i], auto")
    return dev


def _loss(  # noqa: ANN202
    net: IrmNet,
    R: torch.Tensor,
    p: torch.Tensor,
    reach: torch.Tensor,
    score: torch.Tensor,
    w: float,
    w_neg: float,
):
    logits = net(R, p)
    weight = reach + w_neg * (1.0 - reach)
    l_reach = F.binary_cross_entropy_with_logits(logits[:, 0], reach, weight=weight) / weight.mean()
    l_score = F.binary_cross_entropy_with_logits(logits[:, 1], score, weight=reach, reduction="sum")
    l_score = l_score / reach.sum().clamp(min=1.0)
    return l_reach + w * l_score, l_reach, l_score


def reach_bound_m(dataset: VoxelDataset) -> float:
    """The net's reach gate: the farthest reachable training pose's reference point from the shoulder
    (joint 1's axis at the lattice's mid height, NetConfig's), plus one cell (the map has nothing reachable
    beyond it), and never beyond the lattice's own bound (its radius about that axis)."""
    spec = dataset.spec
    s = dataset.train
    R, p = s.R_armbase_ee[s.reachable].astype(np.float64), s.p_armbase_ee_m[s.reachable].astype(np.float64)
    if len(p) == 0:
        return float(spec.r_max_m)
    c = p + R @ np.asarray(spec.ref_point_ee_m)
    shoulder = np.array([*spec.axis_xy_m, 0.5 * (spec.z_min_m + spec.z_max_m)])
    d = float(np.linalg.norm(c - shoulder, axis=1).max())
    return min(d + spec.position_res_m, float(spec.r_max_m))


def _lr_at(config: TrainConfig, progress: float) -> float:
    lo = config.lr * config.min_lr_fraction
    return lo + (config.lr - lo) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, max(0.0, progress))))


def train(
    dataset: VoxelDataset,
    net_config: NetConfig | None = None,
    config: TrainConfig | None = None,
    *,
    robot_hash: str,
    out: str | os.PathLike | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    extra_meta: dict | None = None,
    robot: Robot | None = None,
) -> TrainResult:
    """Train a net on `dataset`, calibrate its threshold against IK on `robot` (default: the packaged one,
    which must have `robot_hash`); writes the weights to `out` (safetensors) when given."""
    spec = dataset.spec
    net_config = replace(  # what the map says of the robot: the reference point and the reach bound
        net_config or NetConfig(),
        ref_point_ee_m=tuple(float(v) for v in spec.ref_point_ee_m),
        reach_m=reach_bound_m(dataset),
        shoulder_z_m=0.5 * float(spec.z_min_m + spec.z_max_m),
        axis_xy_m=tuple(float(v) for v in spec.axis_xy_m),
    )
    config = config or TrainConfig()
    device = resolve_device(config.device)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    net = IrmNet(net_config).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(config.seed)
    train_t, val_t = SampleTensors(dataset.train, device), SampleTensors(dataset.val, device)
    history: list[dict] = []
    best = (math.inf, -1, None)  # (val loss, epoch, state dict)
    start_epoch = 0
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if ckpt_dir is not None:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        if resume and (ckpt_dir / "last.pt").is_file():
            start_epoch, history, best = _load_checkpoint(
                ckpt_dir / "last.pt", net, opt, gen, net_config, config
            )
    n_batches = max(1, math.ceil(train_t.n / config.batch_size))
    t0 = time.perf_counter() - (history[-1]["elapsed_s"] if history else 0.0)
    stopped = "max_epochs"
    stale = sum(1 for h in history[best[1] + 1 :]) if history else 0
    for epoch in range(start_epoch, config.epochs):
        net.train()
        perm = torch.randperm(train_t.n, generator=gen).to(device)
        sums = np.zeros(3)
        bar = tqdm(
            range(n_batches),
            desc=f"irm train {epoch + 1}/{config.epochs}",
            unit="batch",
            disable=not config.progress,
            leave=False,
        )
        for b in bar:
            elapsed = time.perf_counter() - t0
            progress = (epoch + b / n_batches) / config.epochs
            if config.time_budget_s > 0:
                progress = max(progress, elapsed / config.time_budget_s)
            for g in opt.param_groups:
                g["lr"] = _lr_at(config, progress)
            idx = perm[b * config.batch_size : (b + 1) * config.batch_size]
            loss, l_r, l_s = _loss(
                net,
                train_t.R[idx],
                train_t.p[idx],
                train_t.reach[idx],
                train_t.score[idx],
                config.score_weight,
                config.negative_weight,
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums += (loss.item(), l_r.item(), l_s.item())
            if b % 20 == 0:
                bar.set_postfix(loss=f"{sums[0] / (b + 1):.4f}", lr=f"{opt.param_groups[0]['lr']:.1e}")
        bar.close()
        net.eval()
        with torch.no_grad():
            v = np.zeros(3)
            for i in range(0, val_t.n, EVAL_BATCH):
                sl = slice(i, i + EVAL_BATCH)
                parts = _loss(
                    net,
                    val_t.R[sl],
                    val_t.p[sl],
                    val_t.reach[sl],
                    val_t.score[sl],
                    config.score_weight,
                    config.negative_weight,
                )
                v += np.array([x.item() for x in parts]) * (min(val_t.n, i + EVAL_BATCH) - i)
            v /= max(val_t.n, 1)
        vm = evaluate_samples(net, dataset.val, device)
        elapsed = time.perf_counter() - t0
        row = {
            "epoch": epoch + 1,
            "train_loss": sums[0] / n_batches,
            "val_loss": float(v[0]),
            "val_reach_loss": float(v[1]),
            "val_score_loss": float(v[2]),
            "val_f1": vm["f1"],
            "val_score_mae": vm["score_mae"],
            "lr": opt.param_groups[0]["lr"],
            "elapsed_s": elapsed,
        }
        history.append(row)
        improved = row["val_loss"] < best[0] - config.min_delta
        if improved:
            best = (row["val_loss"], epoch, {k: x.detach().clone() for k, x in net.state_dict().items()})
            stale = 0
        else:
            stale += 1
        if config.progress:
            tqdm.write(
                f"epoch {epoch + 1:3d}  train {row['train_loss']:.4f}  val {row['val_loss']:.4f}  "
                f"F1 {row['val_f1']:.4f}  MAE {row['val_score_mae']:.4f}  {elapsed:6.1f} s"
                + ("  *" if improved else "")
            )
        if ckpt_dir is not None:
            _save_checkpoint(
                ckpt_dir / "last.pt", net, opt, gen, epoch + 1, history, best, net_config, config
            )
            if improved:
                torch.save(
                    {"model": best[2], "epoch": epoch + 1, "net_config": net_config.to_dict()},
                    ckpt_dir / "best.pt",
                )
        if stale >= config.patience:
            stopped = "early_stop"
            break
        if config.time_budget_s > 0 and elapsed >= config.time_budget_s:
            stopped = "time_budget"
            break
    train_time_s = time.perf_counter() - t0
    if best[2] is not None:
        net.load_state_dict(best[2])
    net.eval()
    store_dtype = torch.float16 if config.weights_dtype == "float16" else torch.float32
    calibration: dict = {}
    tau = 0.5
    if config.calib_ik_n > 0:
        calibration = calibrate_threshold(
            net, config, store_dtype, robot_hash=robot_hash, robot=robot, val_samples=dataset.val.centres()
        )
        tau = calibration["tau"]
        if config.progress:
            tqdm.write(
                f"threshold: tau {tau:g} on {calibration['n']} IK pairs (seed {calibration['seed']}): "
                f"agreement {calibration['agreement_at_half']:.4f} at 0.5, "
                f"{calibration['agreement_at_tau']:.4f} at tau; IK-best tau without the validation-F1 "
                f"constraint {calibration['unconstrained_tau']:g} ({calibration['time_s']:.1f} s)"
            )
    metrics = {
        "test": evaluate_samples(net, dataset.test.centres(), device, threshold=tau),
        "test_all_kinds": evaluate_samples(net, dataset.test, device, threshold=tau),
        "val": evaluate_samples(net, dataset.val.centres(), device, threshold=tau),
        "reach_threshold": tau,
        "calibration": calibration,
        "best_epoch": best[1] + 1,
        "epochs_run": len(history),
        "stopped": stopped,
        "train_time_s": train_time_s,
        "n_parameters": net.n_parameters(),
    }
    result = TrainResult(
        net,
        history,
        best[1] + 1,
        stopped,
        train_time_s,
        metrics,
        dataset=dataset.summary(),
        reach_threshold=tau,
        calibration=calibration,
    )
    if out is not None:
        meta_train = {
            "train": config.to_dict(),
            "data": dataset.config.to_dict(),
            "dataset_counts": dataset.summary(),
            **(extra_meta or {}),
        }
        result.weights_path = str(out)
        result.file_bytes = save_weights(
            net,
            out,
            robot_hash=robot_hash,
            robot_name=robot.name if robot is not None else None,
            train_config=meta_train,
            metrics=_json_safe(metrics),
            dtype=store_dtype,
            reach_threshold=tau if calibration else None,
            calibration=_json_safe(calibration) if calibration else None,
        )
    return result


def calibrate_threshold(
    net: IrmNet,
    config: TrainConfig,
    store_dtype: torch.dtype,
    *,
    robot_hash: str,
    robot: Robot | None = None,
    val_samples: VoxelSamples | None = None,
) -> dict:
    """irm_model.calibrate.calibrate on the net as its weights file will hold it (rounded to
    `store_dtype`), IK on the training device, `config.calib_ik_n` pairs per protocol part, within
    `config.calib_min_val_f1` on `val_samples` (the validation split's voxel centres)."""
    robot = robot or load_robot()
    if robot.model_hash != robot_hash:
        raise IrmError(
            f"threshold calibration needs the robot the weights are for ({robot_hash!r}); "
            f"got {robot.model_hash!r}: pass robot= to train, or calib_ik_n=0"
        )
    stored = IrmNet(net.config)
    stored.load_state_dict(
        {k: v.detach().to("cpu", store_dtype).float() for k, v in net.state_dict().items()}
    )
    dev = str(next(net.parameters()).device)
    backend = LearnedBackend(stored, robot=robot, device=dev)
    return calibrate(
        backend,
        train_seed=config.seed,
        n=config.calib_ik_n,
        device=dev,
        val_samples=val_samples,
        min_val_f1=config.calib_min_val_f1,
    )


def train_from_map(
    grid_map: VoxelMap,
    *,
    robot_hash: str,
    data_config: DatasetConfig | None = None,
    net_config: NetConfig | None = None,
    config: TrainConfig | None = None,
    out: str | os.PathLike | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    extra_meta: dict | None = None,
    robot: Robot | None = None,
) -> TrainResult:
    """Draw the dataset from a map (a GridMap or BuildResult), train on it and calibrate (see train)."""
    t0 = time.perf_counter()
    dataset = make_dataset(grid_map, data_config)
    data_s = time.perf_counter() - t0
    result = train(
        dataset,
        net_config,
        config,
        robot_hash=robot_hash,
        out=out,
        checkpoint_dir=checkpoint_dir,
        resume=resume,
        extra_meta={"dataset_time_s": data_s, **(extra_meta or {})},
        robot=robot,
    )
    result.metrics["dataset_time_s"] = data_s
    return result


def _json_safe(d: dict) -> dict:
    return json.loads(json.dumps(d, default=float))


def _save_checkpoint(
    path: Path,
    net: IrmNet,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    epoch: int,
    history: list[dict],
    best: tuple,
    net_config: NetConfig,
    config: TrainConfig,
) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "version": CHECKPOINT_VERSION,
            "model": net.state_dict(),
            "optimizer": opt.state_dict(),
            "generator": gen.get_state(),
            "epoch": epoch,
            "history": history,
            "best_val_loss": best[0],
            "best_epoch": best[1],
            "best_model": best[2],
            "net_config": net_config.to_dict(),
            "train_config": config.to_dict(),
        },
        tmp,
    )
    os.replace(tmp, path)


def _load_checkpoint(
    path: Path,
    net: IrmNet,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    net_config: NetConfig,
    config: TrainConfig,
) -> tuple[int, list[dict], tuple]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise IrmError(f"checkpoint {path} does not load: {exc}") from None
    if ck.get("version") != CHECKPOINT_VERSION or ck.get("net_config") != net_config.to_dict():
        raise IrmError(
            f"checkpoint {path} is for another net or version; delete it or train without --resume"
        )
    net.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    gen.set_state(ck["generator"])
    best = (ck["best_val_loss"], ck["best_epoch"], ck["best_model"])
    return int(ck["epoch"]), list(ck["history"]), best
