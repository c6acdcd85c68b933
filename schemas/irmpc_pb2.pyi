from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Header(_message.Message):
    __slots__ = ("seq", "sim_time_ns", "wall_time_ns", "source", "run_id")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    WALL_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    seq: int
    sim_time_ns: int
    wall_time_ns: int
    source: str
    run_id: int
    def __init__(self, seq: _Optional[int] = ..., sim_time_ns: _Optional[int] = ..., wall_time_ns: _Optional[int] = ..., source: _Optional[str] = ..., run_id: _Optional[int] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("x", "y", "z", "qw", "qx", "qy", "qz")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    qw: float
    qx: float
    qy: float
    qz: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., qw: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ...) -> None: ...

class RobotState(_message.Message):
    __slots__ = ("header", "base_x", "base_y", "base_yaw", "base_v", "base_omega", "q", "qd", "tau", "T_world_ee", "arm_holding", "base_holding", "rejected_commands", "tick", "contacts", "base_acc_v", "base_acc_omega", "base_v_lateral", "base_acc_lateral", "q_true", "qd_true", "base_x_true", "base_y_true", "base_yaw_true", "base_v_true", "base_omega_true", "base_v_lateral_true", "T_world_ee_true", "fidelity", "task_time_ns", "base_pose_cov")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    BASE_X_FIELD_NUMBER: _ClassVar[int]
    BASE_Y_FIELD_NUMBER: _ClassVar[int]
    BASE_YAW_FIELD_NUMBER: _ClassVar[int]
    BASE_V_FIELD_NUMBER: _ClassVar[int]
    BASE_OMEGA_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    QD_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_EE_FIELD_NUMBER: _ClassVar[int]
    ARM_HOLDING_FIELD_NUMBER: _ClassVar[int]
    BASE_HOLDING_FIELD_NUMBER: _ClassVar[int]
    REJECTED_COMMANDS_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    CONTACTS_FIELD_NUMBER: _ClassVar[int]
    BASE_ACC_V_FIELD_NUMBER: _ClassVar[int]
    BASE_ACC_OMEGA_FIELD_NUMBER: _ClassVar[int]
    BASE_V_LATERAL_FIELD_NUMBER: _ClassVar[int]
    BASE_ACC_LATERAL_FIELD_NUMBER: _ClassVar[int]
    Q_TRUE_FIELD_NUMBER: _ClassVar[int]
    QD_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_X_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_Y_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_YAW_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_V_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_OMEGA_TRUE_FIELD_NUMBER: _ClassVar[int]
    BASE_V_LATERAL_TRUE_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_EE_TRUE_FIELD_NUMBER: _ClassVar[int]
    FIDELITY_FIELD_NUMBER: _ClassVar[int]
    TASK_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    BASE_POSE_COV_FIELD_NUMBER: _ClassVar[int]
    header: Header
    base_x: float
    base_y: float
    base_yaw: float
    base_v: float
    base_omega: float
    q: _containers.RepeatedScalarFieldContainer[float]
    qd: _containers.RepeatedScalarFieldContainer[float]
    tau: _containers.RepeatedScalarFieldContainer[float]
    T_world_ee: Pose
    arm_holding: bool
    base_holding: bool
    rejected_commands: int
    tick: int
    contacts: int
    base_acc_v: float
    base_acc_omega: float
    base_v_lateral: float
    base_acc_lateral: float
    q_true: _containers.RepeatedScalarFieldContainer[float]
    qd_true: _containers.RepeatedScalarFieldContainer[float]
    base_x_true: float
    base_y_true: float
    base_yaw_true: float
    base_v_true: float
    base_omega_true: float
    base_v_lateral_true: float
    T_world_ee_true: Pose
    fidelity: str
    task_time_ns: int
    base_pose_cov: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., base_x: _Optional[float] = ..., base_y: _Optional[float] = ..., base_yaw: _Optional[float] = ..., base_v: _Optional[float] = ..., base_omega: _Optional[float] = ..., q: _Optional[_Iterable[float]] = ..., qd: _Optional[_Iterable[float]] = ..., tau: _Optional[_Iterable[float]] = ..., T_world_ee: _Optional[_Union[Pose, _Mapping]] = ..., arm_holding: _Optional[bool] = ..., base_holding: _Optional[bool] = ..., rejected_commands: _Optional[int] = ..., tick: _Optional[int] = ..., contacts: _Optional[int] = ..., base_acc_v: _Optional[float] = ..., base_acc_omega: _Optional[float] = ..., base_v_lateral: _Optional[float] = ..., base_acc_lateral: _Optional[float] = ..., q_true: _Optional[_Iterable[float]] = ..., qd_true: _Optional[_Iterable[float]] = ..., base_x_true: _Optional[float] = ..., base_y_true: _Optional[float] = ..., base_yaw_true: _Optional[float] = ..., base_v_true: _Optional[float] = ..., base_omega_true: _Optional[float] = ..., base_v_lateral_true: _Optional[float] = ..., T_world_ee_true: _Optional[_Union[Pose, _Mapping]] = ..., fidelity: _Optional[str] = ..., task_time_ns: _Optional[int] = ..., base_pose_cov: _Optional[_Iterable[float]] = ...) -> None: ...

class BaseState(_message.Message):
    __slots__ = ("header", "tick", "clock_run_id", "x", "y", "yaw", "v", "omega", "v_lateral", "acc_v", "acc_omega", "acc_lateral", "pose_cov", "x_true", "y_true", "yaw_true", "v_true", "omega_true", "v_lateral_true", "holding", "rejected_commands", "contacts", "source", "fidelity")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    CLOCK_RUN_ID_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    V_LATERAL_FIELD_NUMBER: _ClassVar[int]
    ACC_V_FIELD_NUMBER: _ClassVar[int]
    ACC_OMEGA_FIELD_NUMBER: _ClassVar[int]
    ACC_LATERAL_FIELD_NUMBER: _ClassVar[int]
    POSE_COV_FIELD_NUMBER: _ClassVar[int]
    X_TRUE_FIELD_NUMBER: _ClassVar[int]
    Y_TRUE_FIELD_NUMBER: _ClassVar[int]
    YAW_TRUE_FIELD_NUMBER: _ClassVar[int]
    V_TRUE_FIELD_NUMBER: _ClassVar[int]
    OMEGA_TRUE_FIELD_NUMBER: _ClassVar[int]
    V_LATERAL_TRUE_FIELD_NUMBER: _ClassVar[int]
    HOLDING_FIELD_NUMBER: _ClassVar[int]
    REJECTED_COMMANDS_FIELD_NUMBER: _ClassVar[int]
    CONTACTS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    FIDELITY_FIELD_NUMBER: _ClassVar[int]
    header: Header
    tick: int
    clock_run_id: int
    x: float
    y: float
    yaw: float
    v: float
    omega: float
    v_lateral: float
    acc_v: float
    acc_omega: float
    acc_lateral: float
    pose_cov: _containers.RepeatedScalarFieldContainer[float]
    x_true: float
    y_true: float
    yaw_true: float
    v_true: float
    omega_true: float
    v_lateral_true: float
    holding: bool
    rejected_commands: int
    contacts: int
    source: str
    fidelity: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., tick: _Optional[int] = ..., clock_run_id: _Optional[int] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ..., v: _Optional[float] = ..., omega: _Optional[float] = ..., v_lateral: _Optional[float] = ..., acc_v: _Optional[float] = ..., acc_omega: _Optional[float] = ..., acc_lateral: _Optional[float] = ..., pose_cov: _Optional[_Iterable[float]] = ..., x_true: _Optional[float] = ..., y_true: _Optional[float] = ..., yaw_true: _Optional[float] = ..., v_true: _Optional[float] = ..., omega_true: _Optional[float] = ..., v_lateral_true: _Optional[float] = ..., holding: _Optional[bool] = ..., rejected_commands: _Optional[int] = ..., contacts: _Optional[int] = ..., source: _Optional[str] = ..., fidelity: _Optional[str] = ...) -> None: ...

class ArmTorque(_message.Message):
    __slots__ = ("header", "tau", "for_tick", "T_world_ee_ref", "manipulability", "ee_pos_err_m", "ee_rot_err_rad", "task_time_ns", "task_paused")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    FOR_TICK_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_EE_REF_FIELD_NUMBER: _ClassVar[int]
    MANIPULABILITY_FIELD_NUMBER: _ClassVar[int]
    EE_POS_ERR_M_FIELD_NUMBER: _ClassVar[int]
    EE_ROT_ERR_RAD_FIELD_NUMBER: _ClassVar[int]
    TASK_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    TASK_PAUSED_FIELD_NUMBER: _ClassVar[int]
    header: Header
    tau: _containers.RepeatedScalarFieldContainer[float]
    for_tick: int
    T_world_ee_ref: Pose
    manipulability: float
    ee_pos_err_m: float
    ee_rot_err_rad: float
    task_time_ns: int
    task_paused: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., tau: _Optional[_Iterable[float]] = ..., for_tick: _Optional[int] = ..., T_world_ee_ref: _Optional[_Union[Pose, _Mapping]] = ..., manipulability: _Optional[float] = ..., ee_pos_err_m: _Optional[float] = ..., ee_rot_err_rad: _Optional[float] = ..., task_time_ns: _Optional[int] = ..., task_paused: _Optional[bool] = ...) -> None: ...

class BaseCmd(_message.Message):
    __slots__ = ("header", "v", "omega", "for_tick", "vy")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    FOR_TICK_FIELD_NUMBER: _ClassVar[int]
    VY_FIELD_NUMBER: _ClassVar[int]
    header: Header
    v: float
    omega: float
    for_tick: int
    vy: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., v: _Optional[float] = ..., omega: _Optional[float] = ..., for_tick: _Optional[int] = ..., vy: _Optional[float] = ...) -> None: ...

class EeHorizon(_message.Message):
    __slots__ = ("header", "T_world_ee", "sim_time_ns", "twist")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_EE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    TWIST_FIELD_NUMBER: _ClassVar[int]
    header: Header
    T_world_ee: _containers.RepeatedCompositeFieldContainer[Pose]
    sim_time_ns: _containers.RepeatedScalarFieldContainer[int]
    twist: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., T_world_ee: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., sim_time_ns: _Optional[_Iterable[int]] = ..., twist: _Optional[_Iterable[float]] = ...) -> None: ...

class MapGeometry(_message.Message):
    __slots__ = ("x0", "y0", "resolution", "nx", "ny", "nyaw", "cells", "yaw0", "step")
    X0_FIELD_NUMBER: _ClassVar[int]
    Y0_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    NX_FIELD_NUMBER: _ClassVar[int]
    NY_FIELD_NUMBER: _ClassVar[int]
    NYAW_FIELD_NUMBER: _ClassVar[int]
    CELLS_FIELD_NUMBER: _ClassVar[int]
    YAW0_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    x0: float
    y0: float
    resolution: float
    nx: int
    ny: int
    nyaw: int
    cells: _containers.RepeatedScalarFieldContainer[float]
    yaw0: float
    step: int
    def __init__(self, x0: _Optional[float] = ..., y0: _Optional[float] = ..., resolution: _Optional[float] = ..., nx: _Optional[int] = ..., ny: _Optional[int] = ..., nyaw: _Optional[int] = ..., cells: _Optional[_Iterable[float]] = ..., yaw0: _Optional[float] = ..., step: _Optional[int] = ...) -> None: ...

class IrmQuery(_message.Message):
    __slots__ = ("header", "robot_hash", "T_world_ee", "base_x", "base_y", "base_yaw", "sigma_m", "sim_time_ns", "want_map", "map_radius_m")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ROBOT_HASH_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_EE_FIELD_NUMBER: _ClassVar[int]
    BASE_X_FIELD_NUMBER: _ClassVar[int]
    BASE_Y_FIELD_NUMBER: _ClassVar[int]
    BASE_YAW_FIELD_NUMBER: _ClassVar[int]
    SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    WANT_MAP_FIELD_NUMBER: _ClassVar[int]
    MAP_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    header: Header
    robot_hash: str
    T_world_ee: _containers.RepeatedCompositeFieldContainer[Pose]
    base_x: _containers.RepeatedScalarFieldContainer[float]
    base_y: _containers.RepeatedScalarFieldContainer[float]
    base_yaw: _containers.RepeatedScalarFieldContainer[float]
    sigma_m: float
    sim_time_ns: _containers.RepeatedScalarFieldContainer[int]
    want_map: bool
    map_radius_m: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., robot_hash: _Optional[str] = ..., T_world_ee: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., base_x: _Optional[_Iterable[float]] = ..., base_y: _Optional[_Iterable[float]] = ..., base_yaw: _Optional[_Iterable[float]] = ..., sigma_m: _Optional[float] = ..., sim_time_ns: _Optional[_Iterable[int]] = ..., want_map: _Optional[bool] = ..., map_radius_m: _Optional[float] = ...) -> None: ...

class IrmAnswer(_message.Message):
    __slots__ = ("header", "backend", "robot_hash", "score", "grad_x", "grad_y", "grad_yaw", "centroid_x", "centroid_y", "centroid_yaw", "map", "status", "fallback_reason", "query_seq", "compute_ms")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    ROBOT_HASH_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    GRAD_X_FIELD_NUMBER: _ClassVar[int]
    GRAD_Y_FIELD_NUMBER: _ClassVar[int]
    GRAD_YAW_FIELD_NUMBER: _ClassVar[int]
    CENTROID_X_FIELD_NUMBER: _ClassVar[int]
    CENTROID_Y_FIELD_NUMBER: _ClassVar[int]
    CENTROID_YAW_FIELD_NUMBER: _ClassVar[int]
    MAP_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_REASON_FIELD_NUMBER: _ClassVar[int]
    QUERY_SEQ_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_MS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    backend: str
    robot_hash: str
    score: _containers.RepeatedScalarFieldContainer[float]
    grad_x: _containers.RepeatedScalarFieldContainer[float]
    grad_y: _containers.RepeatedScalarFieldContainer[float]
    grad_yaw: _containers.RepeatedScalarFieldContainer[float]
    centroid_x: _containers.RepeatedScalarFieldContainer[float]
    centroid_y: _containers.RepeatedScalarFieldContainer[float]
    centroid_yaw: _containers.RepeatedScalarFieldContainer[float]
    map: MapGeometry
    status: str
    fallback_reason: str
    query_seq: int
    compute_ms: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., backend: _Optional[str] = ..., robot_hash: _Optional[str] = ..., score: _Optional[_Iterable[float]] = ..., grad_x: _Optional[_Iterable[float]] = ..., grad_y: _Optional[_Iterable[float]] = ..., grad_yaw: _Optional[_Iterable[float]] = ..., centroid_x: _Optional[_Iterable[float]] = ..., centroid_y: _Optional[_Iterable[float]] = ..., centroid_yaw: _Optional[_Iterable[float]] = ..., map: _Optional[_Union[MapGeometry, _Mapping]] = ..., status: _Optional[str] = ..., fallback_reason: _Optional[str] = ..., query_seq: _Optional[int] = ..., compute_ms: _Optional[float] = ...) -> None: ...

class BackendSwitch(_message.Message):
    __slots__ = ("header", "backend")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    header: Header
    backend: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., backend: _Optional[str] = ...) -> None: ...

class MpcPlan(_message.Message):
    __slots__ = ("header", "x", "y", "yaw", "v", "omega", "cost_terms", "status", "solve_ms", "fallback", "sim_time_ns", "ref_x", "ref_y", "ref_yaw", "iterations", "irm_backend", "reason", "vy")
    class CostTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    COST_TERMS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    SOLVE_MS_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    REF_X_FIELD_NUMBER: _ClassVar[int]
    REF_Y_FIELD_NUMBER: _ClassVar[int]
    REF_YAW_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    IRM_BACKEND_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    VY_FIELD_NUMBER: _ClassVar[int]
    header: Header
    x: _containers.RepeatedScalarFieldContainer[float]
    y: _containers.RepeatedScalarFieldContainer[float]
    yaw: _containers.RepeatedScalarFieldContainer[float]
    v: _containers.RepeatedScalarFieldContainer[float]
    omega: _containers.RepeatedScalarFieldContainer[float]
    cost_terms: _containers.ScalarMap[str, float]
    status: str
    solve_ms: float
    fallback: str
    sim_time_ns: _containers.RepeatedScalarFieldContainer[int]
    ref_x: _containers.RepeatedScalarFieldContainer[float]
    ref_y: _containers.RepeatedScalarFieldContainer[float]
    ref_yaw: _containers.RepeatedScalarFieldContainer[float]
    iterations: int
    irm_backend: str
    reason: str
    vy: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., x: _Optional[_Iterable[float]] = ..., y: _Optional[_Iterable[float]] = ..., yaw: _Optional[_Iterable[float]] = ..., v: _Optional[_Iterable[float]] = ..., omega: _Optional[_Iterable[float]] = ..., cost_terms: _Optional[_Mapping[str, float]] = ..., status: _Optional[str] = ..., solve_ms: _Optional[float] = ..., fallback: _Optional[str] = ..., sim_time_ns: _Optional[_Iterable[int]] = ..., ref_x: _Optional[_Iterable[float]] = ..., ref_y: _Optional[_Iterable[float]] = ..., ref_yaw: _Optional[_Iterable[float]] = ..., iterations: _Optional[int] = ..., irm_backend: _Optional[str] = ..., reason: _Optional[str] = ..., vy: _Optional[_Iterable[float]] = ...) -> None: ...

class JointPlan(_message.Message):
    __slots__ = ("header", "q", "qd", "sim_time_ns", "n_steps", "planner")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    QD_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    N_STEPS_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    header: Header
    q: _containers.RepeatedScalarFieldContainer[float]
    qd: _containers.RepeatedScalarFieldContainer[float]
    sim_time_ns: _containers.RepeatedScalarFieldContainer[int]
    n_steps: int
    planner: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., q: _Optional[_Iterable[float]] = ..., qd: _Optional[_Iterable[float]] = ..., sim_time_ns: _Optional[_Iterable[int]] = ..., n_steps: _Optional[int] = ..., planner: _Optional[str] = ...) -> None: ...

class ServiceStatus(_message.Message):
    __slots__ = ("header", "service", "state", "counters", "detail")
    class CountersEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    service: str
    state: str
    counters: _containers.ScalarMap[str, int]
    detail: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., service: _Optional[str] = ..., state: _Optional[str] = ..., counters: _Optional[_Mapping[str, int]] = ..., detail: _Optional[str] = ...) -> None: ...

class RunMetrics(_message.Message):
    __slots__ = ("header", "values", "scenario", "planner", "final")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    SCENARIO_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    values: _containers.ScalarMap[str, float]
    scenario: str
    planner: str
    final: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., values: _Optional[_Mapping[str, float]] = ..., scenario: _Optional[str] = ..., planner: _Optional[str] = ..., final: _Optional[bool] = ...) -> None: ...
