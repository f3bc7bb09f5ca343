from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GetModelInfoRequest(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: str
    def __init__(self, model: _Optional[str] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("env_id", "obs_dim", "act_dim", "macro_len", "codebook_size", "model_digest", "model_name", "planner_defaults", "limits", "server_version", "precision", "precision_reason", "model_version", "models")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACT_DIM_FIELD_NUMBER: _ClassVar[int]
    MACRO_LEN_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    MODEL_DIGEST_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    PLANNER_DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    PRECISION_REASON_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODELS_FIELD_NUMBER: _ClassVar[int]
    env_id: str
    obs_dim: int
    act_dim: int
    macro_len: int
    codebook_size: int
    model_digest: str
    model_name: str
    planner_defaults: PlannerSettings
    limits: Limits
    server_version: str
    precision: str
    precision_reason: str
    model_version: str
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    def __init__(self, env_id: _Optional[str] = ..., obs_dim: _Optional[int] = ..., act_dim: _Optional[int] = ..., macro_len: _Optional[int] = ..., codebook_size: _Optional[int] = ..., model_digest: _Optional[str] = ..., model_name: _Optional[str] = ..., planner_defaults: _Optional[_Union[PlannerSettings, _Mapping]] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., server_version: _Optional[str] = ..., precision: _Optional[str] = ..., precision_reason: _Optional[str] = ..., model_version: _Optional[str] = ..., models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ...) -> None: ...

class PlannerSettings(_message.Message):
    __slots__ = ("root_candidates", "root_keep_ratio", "outcome_samples", "codes_per_state", "keep_ratio", "depth", "iterations", "exploration", "widening_alpha", "widening_epsilon", "leaf_parallelism", "selection", "compat", "widening", "parallel_expansion", "no_search", "tree_discount", "reroot_tolerance", "support_penalty", "support_measure", "value_backup")
    ROOT_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    ROOT_KEEP_RATIO_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    CODES_PER_STATE_FIELD_NUMBER: _ClassVar[int]
    KEEP_RATIO_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    EXPLORATION_FIELD_NUMBER: _ClassVar[int]
    WIDENING_ALPHA_FIELD_NUMBER: _ClassVar[int]
    WIDENING_EPSILON_FIELD_NUMBER: _ClassVar[int]
    LEAF_PARALLELISM_FIELD_NUMBER: _ClassVar[int]
    SELECTION_FIELD_NUMBER: _ClassVar[int]
    COMPAT_FIELD_NUMBER: _ClassVar[int]
    WIDENING_FIELD_NUMBER: _ClassVar[int]
    PARALLEL_EXPANSION_FIELD_NUMBER: _ClassVar[int]
    NO_SEARCH_FIELD_NUMBER: _ClassVar[int]
    TREE_DISCOUNT_FIELD_NUMBER: _ClassVar[int]
    REROOT_TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    SUPPORT_PENALTY_FIELD_NUMBER: _ClassVar[int]
    SUPPORT_MEASURE_FIELD_NUMBER: _ClassVar[int]
    VALUE_BACKUP_FIELD_NUMBER: _ClassVar[int]
    root_candidates: int
    root_keep_ratio: float
    outcome_samples: int
    codes_per_state: int
    keep_ratio: float
    depth: int
    iterations: int
    exploration: float
    widening_alpha: float
    widening_epsilon: float
    leaf_parallelism: int
    selection: str
    compat: str
    widening: bool
    parallel_expansion: bool
    no_search: bool
    tree_discount: float
    reroot_tolerance: float
    support_penalty: float
    support_measure: str
    value_backup: str
    def __init__(self, root_candidates: _Optional[int] = ..., root_keep_ratio: _Optional[float] = ..., outcome_samples: _Optional[int] = ..., codes_per_state: _Optional[int] = ..., keep_ratio: _Optional[float] = ..., depth: _Optional[int] = ..., iterations: _Optional[int] = ..., exploration: _Optional[float] = ..., widening_alpha: _Optional[float] = ..., widening_epsilon: _Optional[float] = ..., leaf_parallelism: _Optional[int] = ..., selection: _Optional[str] = ..., compat: _Optional[str] = ..., widening: _Optional[bool] = ..., parallel_expansion: _Optional[bool] = ..., no_search: _Optional[bool] = ..., tree_discount: _Optional[float] = ..., reroot_tolerance: _Optional[float] = ..., support_penalty: _Optional[float] = ..., support_measure: _Optional[str] = ..., value_backup: _Optional[str] = ...) -> None: ...

class Limits(_message.Message):
    __slots__ = ("min_budget_ms", "max_budget_ms", "default_budget_ms", "max_iterations", "max_depth", "max_root_candidates", "max_sessions", "max_tree_nodes", "max_episode_id_len", "max_message_bytes", "session_idle_ttl_s", "max_metadata_bytes")
    MIN_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_DEPTH_FIELD_NUMBER: _ClassVar[int]
    MAX_ROOT_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_TREE_NODES_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODE_ID_LEN_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    SESSION_IDLE_TTL_S_FIELD_NUMBER: _ClassVar[int]
    MAX_METADATA_BYTES_FIELD_NUMBER: _ClassVar[int]
    min_budget_ms: int
    max_budget_ms: int
    default_budget_ms: int
    max_iterations: int
    max_depth: int
    max_root_candidates: int
    max_sessions: int
    max_tree_nodes: int
    max_episode_id_len: int
    max_message_bytes: int
    session_idle_ttl_s: int
    max_metadata_bytes: int
    def __init__(self, min_budget_ms: _Optional[int] = ..., max_budget_ms: _Optional[int] = ..., default_budget_ms: _Optional[int] = ..., max_iterations: _Optional[int] = ..., max_depth: _Optional[int] = ..., max_root_candidates: _Optional[int] = ..., max_sessions: _Optional[int] = ..., max_tree_nodes: _Optional[int] = ..., max_episode_id_len: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., session_idle_ttl_s: _Optional[int] = ..., max_metadata_bytes: _Optional[int] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "seed", "default_budget_ms", "overrides", "model")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    OVERRIDES_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seed: int
    default_budget_ms: int
    overrides: PlannerSettings
    model: str
    def __init__(self, episode_id: _Optional[str] = ..., seed: _Optional[int] = ..., default_budget_ms: _Optional[int] = ..., overrides: _Optional[_Union[PlannerSettings, _Mapping]] = ..., model: _Optional[str] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "seed", "default_budget_ms", "settings", "model", "model_version")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seed: int
    default_budget_ms: int
    settings: PlannerSettings
    model: str
    model_version: str
    def __init__(self, episode_id: _Optional[str] = ..., seed: _Optional[int] = ..., default_budget_ms: _Optional[int] = ..., settings: _Optional[_Union[PlannerSettings, _Mapping]] = ..., model: _Optional[str] = ..., model_version: _Optional[str] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("episode_id", "observation", "budget_ms", "max_iterations", "execute_actions")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    EXECUTE_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    observation: _containers.RepeatedScalarFieldContainer[float]
    budget_ms: int
    max_iterations: int
    execute_actions: int
    def __init__(self, episode_id: _Optional[str] = ..., observation: _Optional[_Iterable[float]] = ..., budget_ms: _Optional[int] = ..., max_iterations: _Optional[int] = ..., execute_actions: _Optional[int] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("action", "macro_actions", "code", "expected_return", "stats", "queue_seconds", "search_seconds", "decision")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    MACRO_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    EXPECTED_RETURN_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    SEARCH_SECONDS_FIELD_NUMBER: _ClassVar[int]
    DECISION_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    macro_actions: _containers.RepeatedScalarFieldContainer[float]
    code: int
    expected_return: float
    stats: SearchStats
    queue_seconds: float
    search_seconds: float
    decision: int
    def __init__(self, action: _Optional[_Iterable[float]] = ..., macro_actions: _Optional[_Iterable[float]] = ..., code: _Optional[int] = ..., expected_return: _Optional[float] = ..., stats: _Optional[_Union[SearchStats, _Mapping]] = ..., queue_seconds: _Optional[float] = ..., search_seconds: _Optional[float] = ..., decision: _Optional[int] = ...) -> None: ...

class SearchStats(_message.Message):
    __slots__ = ("iterations", "nodes", "model_calls", "max_batch", "mean_batch", "model_seconds", "tree_seconds", "budget_cut", "depth", "rerooted", "reused_nodes", "deadline_seconds", "node_budget_hit", "prior_fallback")
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    MODEL_CALLS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MEAN_BATCH_FIELD_NUMBER: _ClassVar[int]
    MODEL_SECONDS_FIELD_NUMBER: _ClassVar[int]
    TREE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    BUDGET_CUT_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    REROOTED_FIELD_NUMBER: _ClassVar[int]
    REUSED_NODES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    NODE_BUDGET_HIT_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FALLBACK_FIELD_NUMBER: _ClassVar[int]
    iterations: int
    nodes: int
    model_calls: int
    max_batch: int
    mean_batch: float
    model_seconds: float
    tree_seconds: float
    budget_cut: bool
    depth: int
    rerooted: bool
    reused_nodes: int
    deadline_seconds: float
    node_budget_hit: bool
    prior_fallback: bool
    def __init__(self, iterations: _Optional[int] = ..., nodes: _Optional[int] = ..., model_calls: _Optional[int] = ..., max_batch: _Optional[int] = ..., mean_batch: _Optional[float] = ..., model_seconds: _Optional[float] = ..., tree_seconds: _Optional[float] = ..., budget_cut: _Optional[bool] = ..., depth: _Optional[int] = ..., rerooted: _Optional[bool] = ..., reused_nodes: _Optional[int] = ..., deadline_seconds: _Optional[float] = ..., node_budget_hit: _Optional[bool] = ..., prior_fallback: _Optional[bool] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("decisions",)
    DECISIONS_FIELD_NUMBER: _ClassVar[int]
    decisions: int
    def __init__(self, decisions: _Optional[int] = ...) -> None: ...

class StreamRequest(_message.Message):
    __slots__ = ("request_id", "start", "act", "end")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    ACT_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    start: StartEpisodeRequest
    act: ActRequest
    end: EndEpisodeRequest
    def __init__(self, request_id: _Optional[int] = ..., start: _Optional[_Union[StartEpisodeRequest, _Mapping]] = ..., act: _Optional[_Union[ActRequest, _Mapping]] = ..., end: _Optional[_Union[EndEpisodeRequest, _Mapping]] = ...) -> None: ...

class StreamResponse(_message.Message):
    __slots__ = ("request_id", "started", "action", "ended", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STARTED_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    ENDED_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    started: StartEpisodeResponse
    action: ActResponse
    ended: EndEpisodeResponse
    error: StreamError
    def __init__(self, request_id: _Optional[int] = ..., started: _Optional[_Union[StartEpisodeResponse, _Mapping]] = ..., action: _Optional[_Union[ActResponse, _Mapping]] = ..., ended: _Optional[_Union[EndEpisodeResponse, _Mapping]] = ..., error: _Optional[_Union[StreamError, _Mapping]] = ...) -> None: ...

class StreamError(_message.Message):
    __slots__ = ("code", "message", "field", "reason")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    field: str
    reason: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...
