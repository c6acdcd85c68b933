"""The learned IRM: f(EE pose in the arm-base frame) -> (reachability probability, normalized score).

Input encoding (all continuous in rotation; `encode`):

* Positions are those of a reference point fixed in the EE frame, c = p + R v (`NetConfig.ref_point_ee_m`:
  the wrist centre, the same point the voxel map bins), whose reach does not depend on the orientation.
* The arm's reachable set is nearly symmetric about joint 1's vertical axis (the Panda's limits ±166°), so
  the pose is expressed in the *azimuth frame*: rotate the arm-base frame about that axis by the reference
  point's azimuth φ = atan2(c_y - a_y, c_x - a_x), a = `NetConfig.axis_xy_m` (the map's: 0 but on the
  Tiago). The position there is (r, 0, z) with r = hypot(c_x - a_x, c_y - a_y), z centred at the
  shoulder (`shoulder_z_m`); the orientation R_az = Rz(-φ) · R_armbase_ee. What is left of the asymmetry
  (joint 1's limits) comes in through (cos φ, sin φ).
* The orientation enters as the 6-D representation of Zhou et al. (the first two columns of R_az),
  continuous over SO(3) unlike Euler angles or quaternions (sign ambiguity).
* Base features u = (r, z, 6-D rotation), scaled to about [-1, 1], plus axis-aligned Fourier features
  sin(2^k π u), cos(2^k π u), k < n_freqs, so a small MLP can make sharp reachability boundaries.
* Near the joint-1 axis (r -> 0) φ is undefined; the azimuth rotation is scaled by ρ = r / sqrt(r² + r0²)
  (r0 = R_BLEND_M), so the terms that need φ fade to 0 on the axis and the encoding stays continuous in
  position too (the z row of R, which needs no φ, is kept as it is).

The MLP (SiLU) has two output logits: reachability (sigmoid -> probability) and the normalized score
given reachability (sigmoid -> [0, 1]). The backend's score is their product (irm_model/learned.py).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from irm_model.errors import IrmError

R_SCALE_M = 1.0  # r and z are divided by this (the arms reach 0.76-1.16 m from joint 2)
Z_OFFSET_M = 0.333  # the Panda's joint 2 height: NetConfig.shoulder_z_m of files that do not carry one
REACH_GATE_M = 0.01  # width of the reach gate's ramp [m]
R_BLEND_M = 0.02  # within about this radius of joint 1's axis the azimuth terms fade out
MLP_BLOCK_ROWS = 1024  # rows per block of the values-only MLP (IrmNet._mlp_blocks): a multiple of 64


@dataclass(frozen=True)
class NetConfig:
    """Network shape. Defaults: ~35 k parameters (~70 KB in float16)."""

    hidden: int = 128
    depth: int = 3
    n_freqs: int = 4
    ref_point_ee_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # v: positions are encoded at p + R v
    reach_m: float = 0.0  # bound on |c - shoulder| (irm_model.train.reach_bound_m); 0 = no gate
    shoulder_z_m: float = Z_OFFSET_M  # height of joint 2 above the arm base: z is centred there
    axis_xy_m: tuple[float, float] = (0.0, 0.0)  # joint 1's axis in the arm base's xy (VoxelSpec.axis_xy_m)

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.depth < 1 or self.n_freqs < 0:
            raise IrmError(f"NetConfig needs hidden >= 1, depth >= 1, n_freqs >= 0; got {self}")

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.axis_xy_m == (0.0, 0.0):  # arms with joint 1 on the arm base's z: their files read as before
            del d["axis_xy_m"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise IrmError(f"unknown NetConfig keys {sorted(unknown)}; valid: {sorted(names)}")
        d = dict(d)
        if "ref_point_ee_m" in d:
            d["ref_point_ee_m"] = tuple(float(v) for v in d["ref_point_ee_m"])
        if "axis_xy_m" in d:
            d["axis_xy_m"] = tuple(float(v) for v in d["axis_xy_m"])
        return cls(**d)


N_BASE_FEATURES = 8  # r, z, 6-D rotation
N_PASS_FEATURES = 2  # ρ cos φ, ρ sin φ (joint 1's limits make the map depend a little on φ)


def n_inputs(config: NetConfig) -> int:
    return N_BASE_FEATURES * (1 + 2 * config.n_freqs) + N_PASS_FEATURES


def encode(
    R_armbase_ee: torch.Tensor,
    p_armbase_ee_m: torch.Tensor,
    freqs: torch.Tensor,
    ref_point_ee_m: torch.Tensor | None = None,
    axis_xy_m: torch.Tensor | None = None,
    shoulder_z_m: float = Z_OFFSET_M,
) -> torch.Tensor:
    """Features (B, n_inputs) of EE poses R (B, 3, 3), p (B, 3) [m] in the arm-base frame; differentiable.

    `freqs` (n_freqs,): the Fourier angular frequencies π·2^k. `ref_point_ee_m` (3,): v, when given the
    position encoded is the reference point c = p + R v (the wrist centre, as the voxel map bins it: its
    reach does not depend on the orientation). r and φ are taken about joint 1's axis, at `axis_xy_m` (2,)
    in the arm base's xy (None: its z axis), about which the reachable set is symmetric (off the arm base's
    z on the Tiago); z is centred at the shoulder, `shoulder_z_m` [m]. Written with few, batched ops: its
    backward pass is most of the cost of a score gradient on a short horizon.
    """
    if ref_point_ee_m is not None:
        p_armbase_ee_m = p_armbase_ee_m + R_armbase_ee @ ref_point_ee_m
    pxy = p_armbase_ee_m[:, :2]  # (B, 2)
    if axis_xy_m is not None:
        pxy = pxy - axis_xy_m
    r2 = (pxy * pxy).sum(1, keepdim=True)  # (B, 1)
    cs = pxy * torch.rsqrt(r2 + R_BLEND_M * R_BLEND_M)  # ρ·(cos φ, sin φ), ρ = r / sqrt(r² + r0²)
    c, s = cs[:, :1], cs[:, 1:]
    Rz_t = torch.cat((c, s, -s, c), 1).view(-1, 2, 2)  # ρ·Rz(-φ), upper 2x2 block
    top = Rz_t @ R_armbase_ee[:, :2, :2]  # rows 0, 1 of R_az, first two columns (B, 2, 2)
    u = torch.cat(
        (
            torch.sqrt(r2 + 1e-12) / R_SCALE_M,
            (p_armbase_ee_m[:, 2:] - shoulder_z_m) / R_SCALE_M,
            top.flatten(1),
            R_armbase_ee[:, 2, :2],
        ),
        1,
    )  # (B, 8)
    a = (u[:, :, None] * freqs).flatten(1)  # (B, 8·n_freqs)
    return torch.cat((u, torch.sin(a), torch.cos(a), cs), 1)


def fourier_freqs(n_freqs: int) -> torch.Tensor:
    """π·2^k for k < n_freqs (float64; cast with the module)."""
    return math.pi * 2.0 ** torch.arange(n_freqs, dtype=torch.float64)


class IrmNet(nn.Module):
    """The MLP: encode(R, p) -> (reach logit, score logit), both (B,)."""

    def __init__(self, config: NetConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetConfig()
        layers: list[nn.Module] = []
        width_in = n_inputs(self.config)
        for _ in range(self.config.depth):
            layers += [nn.Linear(width_in, self.config.hidden), nn.SiLU()]
            width_in = self.config.hidden
        layers.append(nn.Linear(width_in, 2))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("freqs", fourier_freqs(self.config.n_freqs).float(), persistent=False)
        self.register_buffer("ref_point", torch.tensor(self.config.ref_point_ee_m), persistent=False)
        shoulder = (*self.config.axis_xy_m, self.config.shoulder_z_m)  # joint 1's axis at joint 2's height
        self.register_buffer("shoulder", torch.tensor(shoulder), persistent=False)
        # None on an arm with joint 1 on the arm base's z: the encoding's ops stay those of the Panda's nets
        self.axis_xy = torch.tensor(self.config.axis_xy_m) if self.config.axis_xy_m != (0.0, 0.0) else None

    def forward(self, R_armbase_ee: torch.Tensor, p_armbase_ee_m: torch.Tensor) -> torch.Tensor:
        """Logits (B, 2): [:, 0] reachability, [:, 1] normalized score given reachability.

        The reach gate: beyond `reach_m` from the shoulder (the farthest reachable pose of the map, plus a
        cell) the reachability logit drops by softplus((d - reach) / REACH_GATE_M), so the net cannot call
        a pose reachable far outside what it was trained on; smooth, and ~0 inside the bound.
        """
        axis = None if self.axis_xy is None else self.axis_xy.to(p_armbase_ee_m)
        if not torch.is_grad_enabled():  # values only (slices, centroid lattices): the same ops, fewer copies
            return self._forward_values(R_armbase_ee, p_armbase_ee_m, axis)
        logits = self.mlp(
            encode(R_armbase_ee, p_armbase_ee_m, self.freqs, self.ref_point, axis, self.config.shoulder_z_m)
        )
        if self.config.reach_m <= 0:
            return logits
        c = p_armbase_ee_m + R_armbase_ee @ self.ref_point
        d = torch.linalg.vector_norm(c - self.shoulder, dim=1)
        drop = F.softplus((d - self.config.reach_m) / REACH_GATE_M)
        return torch.stack((logits[:, 0] - drop, logits[:, 1]), 1)

    def _forward_values(
        self, R_armbase_ee: torch.Tensor, p_armbase_ee_m: torch.Tensor, axis: torch.Tensor | None
    ) -> torch.Tensor:
        """`forward` without autograd, to the bit: the reference point c is computed once for the encoding
        and the reach gate (forward computes it twice: under autograd, once per use keeps the gradient's
        sums as they are), and the MLP runs in blocks of rows (`_mlp_blocks`)."""
        c = p_armbase_ee_m + R_armbase_ee @ self.ref_point  # as encode computes it
        x = encode(R_armbase_ee, c, self.freqs, None, axis, self.config.shoulder_z_m)
        h = self._mlp_blocks(x)
        if self.config.reach_m <= 0:
            return h
        d = torch.linalg.vector_norm(c - self.shoulder, dim=1)
        drop = F.softplus((d - self.config.reach_m) / REACH_GATE_M)
        return torch.stack((h[:, 0] - drop, h[:, 1]), 1)

    def _mlp_blocks(self, x: torch.Tensor) -> torch.Tensor:
        """self.mlp(x), to the bit, in blocks of MLP_BLOCK_ROWS rows (the last one takes the rest, so every
        block has at least that many), each SiLU overwriting its Linear's fresh output.

        Why blocks: a block's activations (1024 x 128 float32, 0.5 MB) stay in cache from one layer to the
        next; the MPC's centroid lattice (7203 poses, 3.7 MB a layer) did not (about 20 % of its CPU time).
        Why the same bits (measured on this project's x86 machines; another CPU or BLAS may round a row
        differently, within float32, tests/irm_model/test_learned.py): a row's Linear output does not
        depend on how many rows MKL's GEMM is given as long as there are many (measured: 35 to 7203 rows
        agree, 1 and 7 do not; hence no small blocks),
        and every block but the last starts at a multiple of 64 rows, so SiLU's vectorized loop splits the
        elements as it does on the whole tensor (its scalar tail rounds differently).
        """
        n_blocks = max(1, len(x) // MLP_BLOCK_ROWS)
        bounds = [k * MLP_BLOCK_ROWS for k in range(n_blocks)] + [len(x)]
        out = []
        for lo, hi in itertools.pairwise(bounds):
            h = x[lo:hi]
            for layer in self.mlp:
                h = F.silu(h, inplace=True) if isinstance(layer, nn.SiLU) else layer(h)
            out.append(h)
        return out[0] if len(out) == 1 else torch.cat(out)

    def predict(
        self, R_armbase_ee: torch.Tensor, p_armbase_ee_m: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(reachability probability (B,), normalized score (B,)), both in [0, 1]."""
        logits = self(R_armbase_ee, p_armbase_ee_m)
        return torch.sigmoid(logits[:, 0]), torch.sigmoid(logits[:, 1])

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
