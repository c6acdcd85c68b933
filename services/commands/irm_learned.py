"""`irmpc irm train` and `irmpc irm eval`: the learned IRM's subcommands (hooked into services/commands/irm.py).

    irmpc irm train [--map artifacts/irm/grid.npz] [--out artifacts/irm/learned.safetensors] [--device cuda]
    irmpc irm eval  [--map ...] [--weights ...] [--ik-pairs 1000] [--json]

`add_train_parser(sub)` / `add_eval_parser(sub)` add them to the `irm` command's subparsers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from irm_model.dataset import DatasetConfig
from irm_model.network import NetConfig
from irm_model.train import TrainConfig


def _map_args(p: argparse.ArgumentParser) -> None:
    from irm_model.grid import DEFAULT_MAP_PATH
    from services.commands.irm import add_robot_arg

    add_robot_arg(p)
    p.add_argument(
        "--map",
        type=Path,
        default=None,
        help=f"voxel map (default: {DEFAULT_MAP_PATH}; grid-<robot>.npz beside it for another robot)",
    )


def add_train_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from irm_model.learned import DEFAULT_WEIGHTS_PATH

    p = sub.add_parser(
        "train",
        help="train the network on the voxel map",
        description="Train the learned IRM on a voxel map: seeded split, progress bar, checkpoints, early stopping.",
    )
    _map_args(p)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"weights file (default: {DEFAULT_WEIGHTS_PATH}; learned-<robot>.safetensors for another robot)",
    )
    p.add_argument(
        "--checkpoint-dir",
        type=Path,
        default=None,
        help="checkpoints (last.pt, best.pt); default: <out>.ckpt/",
    )
    p.add_argument("--resume", action="store_true", help="continue from <checkpoint-dir>/last.pt")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:i or auto (default: cpu)")
    p.add_argument(
        "--threads",
        type=int,
        default=TrainConfig.threads,
        help="torch CPU threads, 0 = torch's default (default: 1)",
    )
    d, n, t = DatasetConfig(), NetConfig(), TrainConfig()
    g = p.add_argument_group("data")
    counts = (
        ("voxel", "reachable voxel centres"),
        ("near", "poses jittered within reachable voxels"),
        ("boundary", "unreachable voxel centres next to reachable ones"),
        ("boundary-near", "poses ~1 cell off reachable voxels"),
        ("far", "unreachable voxel centres far from them"),
        ("outside", "poses beyond the lattice"),
    )
    for name, what in counts:
        attr = "n_" + name.replace("-", "_")
        g.add_argument(
            f"--n-{name}", type=int, default=getattr(d, attr), help=f"{what} (default {getattr(d, attr)})"
        )
    g.add_argument(
        "--data-scale",
        type=float,
        default=None,
        help="multiply every count (e.g. 0.01: a smoke test; default: the robot file's [irm] "
        "train_data_scale, else 1); the default time budget grows with it",
    )
    g = p.add_argument_group("network")
    g.add_argument("--hidden", type=int, default=n.hidden)
    g.add_argument("--depth", type=int, default=n.depth)
    g.add_argument("--n-freqs", type=int, default=n.n_freqs, help="Fourier feature octaves")
    g = p.add_argument_group("optimization")
    g.add_argument("--epochs", type=int, default=t.epochs)
    g.add_argument("--batch-size", type=int, default=t.batch_size)
    g.add_argument("--lr", type=float, default=t.lr)
    g.add_argument(
        "--patience", type=int, default=t.patience, help="early stopping: epochs without improvement"
    )
    g.add_argument(
        "--time-budget-s",
        type=float,
        default=None,
        help=f"wall-time budget [s]; 0 = none (default {t.time_budget_s:g} times the data scale, at least 1)",
    )
    g.add_argument("--seed", type=int, default=0, help="seeds the split, the init and the batches")
    g.add_argument("--weights-dtype", choices=("float16", "float32"), default=t.weights_dtype)
    g = p.add_argument_group("threshold calibration")
    g.add_argument(
        "--calib-ik-pairs",
        type=int,
        default=t.calib_ik_n,
        help="IK calibration of the reach threshold: N random base poses per fixed EE pose + N near the "
        f"boundary, seed 1000000 + --seed (default {t.calib_ik_n}; 0: no calibration, threshold 0.5)",
    )
    g.add_argument(
        "--calib-min-val-f1",
        type=float,
        default=t.calib_min_val_f1,
        help="only thresholds whose F1 against the map on the validation split reaches this compete "
        f"(0.5 always does; default {t.calib_min_val_f1}; 0: maximize IK agreement alone)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=run_train)
    return p


def add_eval_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from irm_model.learned import DEFAULT_WEIGHTS_PATH

    p = sub.add_parser(
        "eval",
        help="compare the network with the grid (held-out voxels, IK, size, speed)",
        description="The network against the grid: F1 and score MAE on held-out voxels, agreement with IK "
        "on random base poses, file sizes, query throughput and slice time.",
    )
    _map_args(p)
    p.add_argument(
        "--weights",
        type=Path,
        default=None,
        help=f"(default: {DEFAULT_WEIGHTS_PATH}; learned-<robot>.safetensors for another robot)",
    )
    p.add_argument("--ik-pairs", type=int, default=1000, help="random base poses checked against IK")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="device of the network and of IK (default: cpu)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads, 0 = torch's default (default: 1)"
    )
    p.add_argument("--no-speed", action="store_true", help="skip the speed figures")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=run_eval)
    return p


def run_train(args: argparse.Namespace) -> int:
    from irm_model.errors import IrmError
    from irm_model.grid import GridBackend, default_map_path
    from irm_model.learned import default_weights_path
    from irm_model.train import train_from_map
    from services.commands.parsing import robot_from_flag
    from services.errors import ServicesError

    try:
        robot = robot_from_flag(args.robot)
        out_path = args.out or default_weights_path(robot)
        grid = GridBackend.from_file(args.map, robot)
        k = args.data_scale if args.data_scale is not None else robot.irm.train_data_scale
        data = DatasetConfig(
            n_voxel=int(k * args.n_voxel),
            n_near=int(k * args.n_near),
            n_boundary=int(k * args.n_boundary),
            n_boundary_near=int(k * args.n_boundary_near),
            n_far=int(k * args.n_far),
            n_outside=int(k * args.n_outside),
            seed=args.seed,
        )
        net = NetConfig(hidden=args.hidden, depth=args.depth, n_freqs=args.n_freqs)
        cfg = TrainConfig(
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            patience=args.patience,
            time_budget_s=TrainConfig.time_budget_s * max(1.0, k)
            if args.time_budget_s is None
            else args.time_budget_s,
            seed=args.seed,
            device=args.device,
            threads=args.threads,
            weights_dtype=args.weights_dtype,
            calib_ik_n=args.calib_ik_pairs,
            calib_min_val_f1=args.calib_min_val_f1,
            progress=not args.no_progress,
        )
        meta = grid.map.meta
        map_info = {k: meta[k] for k in ("samples", "seed", "n_cells_occupied", "created_utc") if k in meta}
        map_info["path"] = str(args.map or default_map_path(robot))
        map_info["robot"] = robot.name
        t0 = time.perf_counter()
        res = train_from_map(
            grid.map,
            robot_hash=robot.model_hash,
            data_config=data,
            net_config=net,
            config=cfg,
            out=out_path,
            checkpoint_dir=args.checkpoint_dir or out_path.with_name(out_path.name + ".ckpt"),
            resume=args.resume,
            extra_meta={"map": map_info},
            robot=robot,
        )
        total_s = time.perf_counter() - t0
    except IrmError as exc:
        raise ServicesError(str(exc)) from None
    test = res.metrics["test"]
    grid_bytes = int(meta.get("file_bytes", 0))
    cal = res.calibration
    out = {
        "f1": test["f1"],
        "f1_at_half": test.get("at_half", test)["f1"],
        "score_mae": test["score_mae"],
        "reach_threshold": res.reach_threshold,
        "calibration": cal,
        "test": test,
        "robot": robot.name,
        "weights": str(out_path),
        "file_bytes": res.file_bytes,
        "grid_file_bytes": grid_bytes,
        "size_ratio": grid_bytes / res.file_bytes if res.file_bytes else None,
        "n_parameters": res.metrics["n_parameters"],
        "train_time_s": res.train_time_s,
        "total_time_s": total_s,
        "dataset_time_s": res.metrics.get("dataset_time_s"),
        "epochs_run": len(res.history),
        "best_epoch": res.best_epoch,
        "stopped": res.stopped,
        "device": args.device,
        "dataset": res.dataset,
    }
    if args.json:
        print(json.dumps(out, indent=2, sort_keys=True))
    else:
        print(
            f"trained in {res.train_time_s:.0f} s ({len(res.history)} epochs, {res.stopped}, best epoch "
            f"{res.best_epoch}); held-out F1 {test['f1']:.4f}, score MAE {test['score_mae']:.4f}; "
            f"{res.file_bytes} bytes ({out['size_ratio'] or 0:.0f}x smaller than the grid) -> {out_path}",
            file=sys.stderr,
        )
        if cal:
            print(
                f"reach threshold {cal['tau']:g} (IK agreement on {cal['n']} calibration pairs, seed "
                f"{cal['seed']}: {cal['agreement_at_half']:.4f} at 0.5, {cal['agreement_at_tau']:.4f} at "
                f"{cal['tau']:g}; IK-best without the validation-F1 floor {cal['unconstrained_tau']:g}; "
                f"{cal['time_s']:.0f} s)",
                file=sys.stderr,
            )
        else:
            print("reach threshold 0.5 (not calibrated: --calib-ik-pairs 0)", file=sys.stderr)
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from irm_model.errors import IrmError
    from irm_model.evaluate import evaluate
    from irm_model.grid import GridBackend
    from irm_model.learned import LearnedBackend
    from services.commands.parsing import robot_from_flag
    from services.errors import ServicesError

    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    try:
        robot = robot_from_flag(args.robot)
        grid = GridBackend.from_file(args.map, robot)
        learned = LearnedBackend(args.weights, robot=robot, device=args.device)
        out = evaluate(
            grid, learned, ik_n=args.ik_pairs, seed=args.seed, device=args.device, speed=not args.no_speed
        )
    except IrmError as exc:
        raise ServicesError(str(exc)) from None
    for note in out["notes"]:
        print(f"irmpc irm eval: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(out, indent=2, sort_keys=True))
        return 0
    ik, size = out["ik_agreement"], out["size"]
    tau = out["learned_threshold"]
    at_half = (
        f" (at 0.5: F1 {out['f1_at_half']:.4f}, IK {ik['learned_at_half']:.4f})"
        if "learned_at_half" in ik
        else ""
    )
    lines = [
        f"learned threshold: P > {tau:g} ({'calibrated' if out['learned_threshold_calibrated'] else 'default'})"
        + at_half,
        f"held-out voxels ({out['held_out']['n']}): F1 {out['f1']:.4f}  score MAE {out['score_mae']:.4f}",
        f"IK agreement on {ik['n']} random base poses ({ik['ik_reachable_fraction']:.0%} reachable): "
        f"learned {ik['learned']:.4f}, grid {ik['grid']:.4f}",
        f"size: learned {size['learned_file_bytes']} B, grid {size['grid_file_bytes']} B (x{size['ratio'] or 0:.0f})",
    ]
    for name, sp in out.get("speed", {}).items():
        lines.append(
            f"{name:8s} slice {sp['slice_ms']:.1f} ms  {sp['queries_per_s']:.3g} queries/s  "
            f"horizon score+grad {sp['horizon_grad_ms']:.2f} ms"
        )
    print("\n".join(lines))
    return 0
