"""The shipped robot files (TOML): sim/robots/<name>.toml, loaded by `sim.robot.load_robot(name)`.

A robot file has these keys (sim/robot/files.py checks them; an unknown key is an error):

* `name`, `description`: strings.
* `[urdf]`: `file` (a path relative to the robot file) or `wheel` ("distribution==version", e.g.
  "example-robot-data==6.0.0") and `member` (the URDF's path inside the wheel; `make robots`, i.e.
  `python -m sim.robots.extract`, takes it out into build/robots).
* `[arm]`: `joints` (the arm's joint names from the arm base out: the movable joints of the chain from
  `base_link` to `flange_link`), `base_link` (the arm base link: the IRM's and the Jacobian's frame),
  `flange_link` (the EE frame; a link of the URDF), `home_rad` (the home posture, one angle per joint,
  inside the limits) and optional `[arm.limits.<joint>]` with `lower_rad`, `upper_rad`, `velocity_radps`,
  `effort_nm` for joints whose URDF <limit> lacks them (or to override it).
* `[base]`: `link` (the base link, the URDF's root: MuJoCo's planar base joints go on it), `kind`
  (`skid_steer` | `diff_drive` | `omni`), `model` (a line for `irmpc info`), `length_m`, `width_m`,
  `height_m`, `mass_kg`, `v_max_mps`, `omega_max_radps`, `a_max_mps2`, `alpha_max_radps2`.
* `[mount]` (optional; for an arm URDF without a base): `xyz` [m], `rpy` [rad] of the URDF's root link on
  a box base made from `[base]` and named `base.link`.
* `[tool]` (optional): `xyz`, `rpy` of the tool frame on the flange (default: none, EE = flange).
* `[fixed_joints]` (optional): `<joint> = value` (rad or m) holds a movable non-arm joint (a torso lift);
  any other movable non-arm joint is held at 0.
* `[friction]` (optional): the arm's identified joint friction, the sigmoid model of Gaz et al. (RA-L 2019;
  sim.robot.JointFriction): `phi1` [N·m], `phi2` [s/rad], `phi3` [rad/s], one value per arm joint each
  (a list of another length is an error naming the field and the length arm.joints asks for), and
  `source` (where they come from: a paper, an identification). The plant's only: the fidelity profile's
  `friction` component applies it; a robot file without it has that component off (one log line says so).
* `[irm]` (optional): how `irmpc irm build --robot R` builds R's map when its flags are left out:
  `angle_res_rad` (the orientation bin, in (0, π/2]; default π/8) and `erode_orientation` (0 off, else
  1-6: a voxel stays reachable only where that many of its 6 orientation neighbours are reachable too,
  irm_model.grid.erode_orientation), and for `irmpc irm train --robot R`, `train_data_scale` (its
  dataset counts and time budget times this, in (0, 100]; default 1). Build and training settings, not the
  model: `model_hash` does not see them.
* `[planner]` (optional): `offset_m` [m, >= 0], the `offset` base planner's distance of the EE ahead of the
  base origin along its heading (services/planner/simple.py). Left out: the robot's horizontal reach at
  its home posture (the EE's distance from the base origin on the ground), computed from its kinematics.
  The Panda-Scout's file gives 0.5 (its home reach is 0.507 m): the number its runs were made with. Like
  every key here but the URDF and the tool frame, it does not change `Robot.model_hash`.
"""
